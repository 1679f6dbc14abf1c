//! The Prisoner Escape simulation (reference Part B): a fugitive that plans an A* path through
//! dense forest to an unknown hideout and evades the trackers it sees; five search parties and
//! a helicopter that search, then chase the detections; static cameras. Every episode is a pure
//! function of (seed, detection factor): the world and the policies draw from one ChaCha8 stream.
//!
//! The trackers intercept by B4's rule with its chase and meet phases (`Intercept::Phased`;
//! `[simulate.trackers]` also offers the earlier simplified rule, more helicopters, pursuit and
//! a reporting delay). Simplified on purpose (ARCHITECTURE.md): the fugitive's evasion follows
//! rules B3.1–B3.5 with one evasive heading per episode of being tracked.

use std::collections::{BinaryHeap, VecDeque};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::world::{self, dist, in_mountain, Terrain, HIDEOUT_RADIUS, KNOWN_HIDEOUTS, MAX_STEPS, SIZE, UNKNOWN_HIDEOUTS};

/// Who saw the fugitive (the first detector that did, in camera → helicopter → search party order).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Detector {
    Camera,
    Helicopter,
    SearchParty,
}

impl Detector {
    /// The type factor c of the detection radius.
    pub fn factor(self) -> f64 {
        match self {
            Detector::Camera => 1.0,
            Detector::Helicopter => 0.5,
            Detector::SearchParty => 0.75,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Detector::Camera => "camera",
            Detector::Helicopter => "helicopter",
            Detector::SearchParty => "search_party",
        }
    }
}

/// How the helicopters react to a detection (the search parties always intercept).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum HelicopterChase {
    /// B4's rule, simplified: fly to the foot of the perpendicular onto the fugitive's estimated
    /// line, then follow it (what the search parties do).
    #[default]
    Intercept,
    /// Fly to the last detection reported and hover there until the next one, as the trackers
    /// of the authors' later data collector do (`SimplifiedBlueHeuristic` steers every tracker
    /// at the last detected location each minute).
    Pursue,
}

/// How an intercepting tracker uses the fugitive's line estimated from the last two detections.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Intercept {
    /// Fly to the foot of the perpendicular onto the line, then along it at up to 22 cells/min
    /// (this simulator's rule until 2026-12-22).
    Simplified,
    /// B4 in full (OM `plan_path_to_intercept`): within one step of the detection, go there
    /// (and spiral around it); ahead of the fugitive, go to the foot and then chase along the
    /// line (22 cells/min) if the fugitive passes the foot first, or meet it against the line
    /// (8 cells/min) if the tracker is there first, each after as many full-speed minutes as
    /// close the gap to a buffer (30 cells chasing, 200 meeting); behind it, go to the
    /// detection and chase.
    #[default]
    Phased,
}

/// The trackers of a world: how many helicopters, how they chase, and how late a detection
/// reaches them. With the detection factor these set how often the fugitive is seen. The
/// default is the reference's balance_game world; docs/log (2026-12-22) measures the others
/// against GrAMMI's detection rates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Trackers {
    /// Helicopters (balance_game: one; GrAMMI's dataset code comments "5 search parties and 2
    /// helicopters").
    pub helicopters: usize,
    pub helicopter_chase: HelicopterChase,
    /// The rule of every tracker that intercepts.
    pub intercept: Intercept,
    /// Minutes between a detection and the trackers acting on it (0: they head for it the
    /// next minute).
    pub report_delay_min: usize,
}

impl Default for Trackers {
    fn default() -> Self {
        Self { helicopters: 1, helicopter_chase: HelicopterChase::Intercept, intercept: Intercept::Phased, report_delay_min: 0 }
    }
}

pub const FUGITIVE_MAX_SPEED: f64 = 7.5;
pub const SEARCH_PARTY_SPEED: f64 = 6.5;
pub const HELICOPTER_SPEED: f64 = 127.0;
pub const SEARCH_PARTIES: usize = 5;
/// The helicopter flies t mod 240 < 200: 200 minutes of battery, 40 of recharge.
pub fn helicopter_flying(t: usize) -> bool {
    t % 240 < 200
}

/// Within the hideout radius of any of `hideouts` (the episode ends there).
pub fn at_hideout(p: (i32, i32), hideouts: &[(i32, i32)]) -> bool {
    hideouts.iter().any(|h| dist((p.0 as f64, p.1 as f64), (h.0 as f64, h.1 as f64)) <= HIDEOUT_RADIUS)
}

/// Detection probability at distance d of a detector with radius r: certain inside r, falling
/// linearly to zero at 3r (B2).
pub fn detection_probability(d: f64, r: f64) -> f64 {
    if r <= 0.0 || d > 3.0 * r {
        0.0
    } else if d < r {
        1.0
    } else {
        1.0 - (d - r) / (2.0 * r)
    }
}

/// r = detection_factor · ρ(detector's cell) · c_type · s (s: the fugitive's commanded speed).
pub fn detection_radius(factor: f64, density_at_detector: f64, kind: Detector, speed: f64) -> f64 {
    factor * density_at_detector * kind.factor() * speed
}

/// One minute of an episode, recorded after the step (t = 0 is the start).
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub t: usize,
    pub x: i32,
    pub y: i32,
    /// The fugitive's commanded speed (cells/min).
    pub speed: f64,
    pub detected_by: Option<Detector>,
    /// Where the helicopter was (for maps).
    pub helicopter: (i32, i32),
}

#[derive(Debug, Clone)]
pub struct Episode {
    pub seed: u64,
    pub detection_factor: f64,
    pub start: (i32, i32),
    pub known_hideout: (i32, i32),
    pub unknown_hideouts: [(i32, i32); 2],
    pub steps: Vec<Step>,
}

impl Episode {
    /// True when the episode ended at a hideout (false: out of time).
    pub fn reached_hideout(&self) -> bool {
        self.steps.last().is_some_and(|s| at_hideout((s.x, s.y), &[self.known_hideout, self.unknown_hideouts[0], self.unknown_hideouts[1]]))
    }

    /// Detected minutes / minutes (t ≥ 1), as the reference's collector prints it.
    pub fn detection_rate(&self) -> f64 {
        let n = self.steps.len().saturating_sub(1).max(1);
        self.steps.iter().skip(1).filter(|s| s.detected_by.is_some()).count() as f64 / n as f64
    }
}

/// The detection rate of a set of episodes: the mean of theirs (0 for none).
pub fn mean_detection_rate(episodes: &[Episode]) -> f64 {
    episodes.iter().map(Episode::detection_rate).sum::<f64>() / episodes.len().max(1) as f64
}

/// The evader's coarse planning grid (B3): the forest map with mountain cells at −1, min-pooled
/// over 20 × 20 blocks, the last 8 blocks cut (114 × 114; the reference's cut of blocks, not
/// pixels, kept), read back at 2428/114 cells per index.
pub struct PlanGrid {
    pub n: usize,
    pub value: Vec<f64>,
    pub scale: f64,
}

impl PlanGrid {
    pub fn new(terrain: &Terrain) -> Self {
        let blocks = (SIZE as usize).div_ceil(20);
        let n = blocks - 8;
        let mut value = vec![f64::INFINITY; n * n];
        for i in 0..n {
            for j in 0..n {
                let mut m = f64::INFINITY;
                for x in (20 * i) as i32..(20 * i + 20) as i32 {
                    for y in (20 * j) as i32..(20 * j + 20) as i32 {
                        let v = if x >= SIZE || y >= SIZE {
                            0.0
                        } else if in_mountain(x, y) {
                            -1.0
                        } else {
                            terrain.density(x, y)
                        };
                        m = m.min(v);
                    }
                }
                value[i * n + j] = m;
            }
        }
        Self { n, value, scale: SIZE as f64 / n as f64 }
    }

    fn index(&self, p: (i32, i32)) -> (usize, usize) {
        let f = |v: i32| ((v as f64 / self.scale) as usize).min(self.n - 1);
        (f(p.0), f(p.1))
    }

    /// A* (8-connected; entering a cell costs its step plus value·1000, the priority adds the
    /// euclidean distance and the value·1000 again, as the reference) from `from` to `to`:
    /// waypoints in map cells, first the true start, last the true goal.
    pub fn plan(&self, from: (i32, i32), to: (i32, i32)) -> Vec<(i32, i32)> {
        let n = self.n;
        let (s, g) = (self.index(from), self.index(to));
        let idx = |c: (usize, usize)| c.0 * n + c.1;
        let mut cost = vec![f64::INFINITY; n * n];
        let mut prev = vec![usize::MAX; n * n];
        #[derive(PartialEq)]
        struct Q(f64, usize);
        impl Eq for Q {}
        impl PartialOrd for Q {
            fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
                Some(self.cmp(o))
            }
        }
        impl Ord for Q {
            fn cmp(&self, o: &Self) -> std::cmp::Ordering {
                o.0.total_cmp(&self.0).then(o.1.cmp(&self.1))
            }
        }
        let mut heap = BinaryHeap::new();
        cost[idx(s)] = 0.0;
        heap.push(Q(0.0, idx(s)));
        let mut done = vec![false; n * n];
        while let Some(Q(_, u)) = heap.pop() {
            if done[u] {
                continue;
            }
            done[u] = true;
            if u == idx(g) {
                break;
            }
            let (ui, uj) = (u / n, u % n);
            for (di, dj) in [(-1i64, -1i64), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)] {
                let (vi, vj) = (ui as i64 + di, uj as i64 + dj);
                if vi < 0 || vj < 0 || vi >= n as i64 || vj >= n as i64 {
                    continue;
                }
                let v = vi as usize * n + vj as usize;
                let val = self.value[v];
                if val <= 0.0 && v != idx(g) {
                    continue;
                }
                let step = if di != 0 && dj != 0 { std::f64::consts::SQRT_2 } else { 1.0 };
                let c = cost[u] + step + val.max(0.0) * 1000.0;
                if c < cost[v] {
                    cost[v] = c;
                    prev[v] = u;
                    let h = (((vi - g.0 as i64).pow(2) + (vj - g.1 as i64).pow(2)) as f64).sqrt();
                    heap.push(Q(c + h + val.max(0.0) * 1000.0, v));
                }
            }
        }
        let mut cells = Vec::new();
        let mut u = idx(g);
        if prev[u] == usize::MAX && u != idx(s) {
            return vec![from, to];
        }
        while u != idx(s) {
            cells.push(u);
            u = prev[u];
        }
        cells.reverse();
        let mut path = vec![from];
        // Interior cells back to map coordinates; the goal cell is the true goal.
        if !cells.is_empty() {
            cells.pop();
        }
        path.extend(cells.iter().map(|&c| (((c / n) as f64 * self.scale) as i32, ((c % n) as f64 * self.scale) as i32)));
        path.push(to);
        path
    }
}

/// A tracker: where it is and the legs it still has to fly or walk.
struct Agent {
    kind: Detector,
    pos: (i32, i32),
    speed: f64,
    legs: VecDeque<((i32, i32), f64)>,
    /// After the intercept point: move along the fugitive's estimated line.
    follow: Option<Follow>,
    /// Pursuing: the last detection reported, flown to and hovered over.
    hover: Option<(i32, i32)>,
    chase: HelicopterChase,
    intercept: Intercept,
}

/// Along the fugitive's line: the heading, full-speed minutes left, then the slow speed.
#[derive(Debug, Clone, Copy)]
struct Follow {
    heading: f64,
    fast_min: f64,
    slow: f64,
}

fn random_free_point(rng: &mut ChaCha8Rng) -> (i32, i32) {
    loop {
        let p = (rng.random_range(0..SIZE), rng.random_range(0..SIZE));
        if !in_mountain(p.0, p.1) {
            return p;
        }
    }
}

fn clip(v: f64) -> i32 {
    (v.round() as i32).clamp(0, SIZE - 1)
}

/// Heading `desired` bent around the mountain (B3): inside 140 of its centre run straight away,
/// inside 150 take the tangent closest to the desired heading.
fn avoid_mountain(pos: (i32, i32), desired: f64) -> f64 {
    let (dx, dy) = ((pos.0 - world::MOUNTAIN.0) as f64, (pos.1 - world::MOUNTAIN.1) as f64);
    let d = (dx * dx + dy * dy).sqrt();
    let away = dy.atan2(dx);
    if d < 140.0 {
        away
    } else if d < 150.0 {
        let (t1, t2) = (away + std::f64::consts::FRAC_PI_2, away - std::f64::consts::FRAC_PI_2);
        let diff = |a: f64| (a - desired).sin().abs() + (1.0 - (a - desired).cos());
        if diff(t1) <= diff(t2) {
            t1
        } else {
            t2
        }
    } else {
        desired
    }
}

impl Agent {
    /// One minute of movement toward the current leg (or along the followed heading).
    fn step(&mut self, rng: &mut ChaCha8Rng) {
        if let Some(target) = self.hover {
            let d = dist(fp(self.pos), fp(target));
            if d >= 0.5 {
                self.advance(heading_to(self.pos, target), d.min(self.speed));
            }
            return;
        }
        if self.legs.is_empty() && self.follow.is_none() {
            self.plan_search(rng);
        }
        let (dir, speed) = if let Some(((tx, ty), cap)) = self.legs.front().copied() {
            let (dx, dy) = ((tx - self.pos.0) as f64, (ty - self.pos.1) as f64);
            let d = (dx * dx + dy * dy).sqrt();
            if d < 10.0 {
                self.legs.pop_front();
                if self.legs.is_empty() && self.follow.is_none() && self.kind != Detector::Camera {
                    self.plan_spiral();
                }
                return;
            }
            (dy.atan2(dx), d.min(self.speed.min(cap)))
        } else if let Some(f) = self.follow.as_mut() {
            let speed = if f.fast_min > 0.0 {
                f.fast_min -= 1.0;
                self.speed
            } else {
                self.speed.min(f.slow)
            };
            (f.heading, speed)
        } else {
            return;
        };
        let next = self.advance(dir, speed);
        if self.follow.is_some() && (next.0 == 0 || next.1 == 0 || next.0 == SIZE - 1 || next.1 == SIZE - 1) {
            self.follow = None;
        }
    }

    /// One move of `speed` cells toward `desired`, bent around the mountain; a move into it is
    /// not made. Returns the cell aimed at.
    fn advance(&mut self, desired: f64, speed: f64) -> (i32, i32) {
        let dir = avoid_mountain(self.pos, desired);
        let next = (clip(self.pos.0 as f64 + speed * dir.cos()), clip(self.pos.1 as f64 + speed * dir.sin()));
        if !in_mountain(next.0, next.1) {
            self.pos = next;
        }
        next
    }

    /// How far ahead of `last` along `heading` the tracker stands (its foot of the
    /// perpendicular onto the fugitive's line; negative: behind the detection).
    fn along_line(&self, last: (i32, i32), heading: f64) -> f64 {
        (self.pos.0 - last.0) as f64 * heading.cos() + (self.pos.1 - last.1) as f64 * heading.sin()
    }

    fn plan_search(&mut self, rng: &mut ChaCha8Rng) {
        let p = random_free_point(rng);
        self.legs.push_back((p, self.speed));
    }

    /// A square spiral around the point reached: legs 44·k, k = 1…7, east, north, west, south.
    fn plan_spiral(&mut self) {
        let mut p = self.pos;
        for i in 0..14 {
            let len = 44 * (i as i32 / 2 + 1);
            let (dx, dy) = [(1, 0), (0, 1), (-1, 0), (0, -1)][i % 4];
            p = ((p.0 + dx * len).clamp(0, SIZE - 1), (p.1 + dy * len).clamp(0, SIZE - 1));
            self.legs.push_back((p, 30.0));
        }
    }

    /// A detection arrived: go where it was (the first one), or intercept the fugitive's line.
    fn on_detection(&mut self, last: (i32, i32), velocity: Option<(f64, f64)>, rng: &mut ChaCha8Rng) {
        if self.chase == HelicopterChase::Pursue {
            self.hover = Some(last);
            return;
        }
        self.legs.clear();
        self.follow = None;
        if self.intercept == Intercept::Phased {
            if let Some(v) = velocity.filter(|v| v.0.hypot(v.1) > 1e-6) {
                self.plan_phased(last, v);
                return;
            }
        }
        match velocity {
            Some((vx, vy)) if vx.hypot(vy) > 1e-6 => {
                let heading = vy.atan2(vx);
                let (ux, uy) = (heading.cos(), heading.sin());
                // Foot of the perpendicular from the agent onto the line, not behind the detection.
                let along = self.along_line(last, heading).max(0.0);
                let foot = (clip(last.0 as f64 + along * ux), clip(last.1 as f64 + along * uy));
                self.legs.push_back((foot, self.speed));
                self.follow = Some(Follow { heading, fast_min: 0.0, slow: 22.0 });
            }
            _ => {
                let mut p = last;
                if dist((p.0 as f64, p.1 as f64), (world::MOUNTAIN.0 as f64, world::MOUNTAIN.1 as f64)) < 161.0 {
                    p = (clip((p.0 + rng.random_range(-200..=200)) as f64), clip((p.1 + rng.random_range(-200..=200)) as f64));
                }
                self.legs.push_back((p, self.speed));
            }
        }
    }
}

impl Agent {
    /// B4's intercept with its chase and meet phases (`Intercept::Phased`); `v` is the
    /// fugitive's estimated velocity, `last` the detection.
    fn plan_phased(&mut self, last: (i32, i32), v: (f64, f64)) {
        let (own, speed) = (self.speed, v.0.hypot(v.1));
        let heading = v.1.atan2(v.0);
        // Full-speed minutes that close `gap` to `buffer` at the closing speed, less one.
        let fast = |gap: f64, buffer: f64, closing: f64| {
            let t = if closing > 0.0 { (gap - buffer) / closing } else { 0.0 };
            if t > 1.0 {
                t - 1.0
            } else {
                0.0
            }
        };
        let to_last = dist(fp(self.pos), fp(last));
        if to_last < own {
            // Within a step: go there, and spiral around it on arrival.
            self.legs.push_back((last, own));
            return;
        }
        let (ux, uy) = (heading.cos(), heading.sin());
        let along = self.along_line(last, heading);
        if along > 0.0 {
            let foot = ((last.0 as f64 + along * ux).round(), (last.1 as f64 + along * uy).round());
            let on_map = |c: f64| (0.0..SIZE as f64).contains(&c);
            let cell = (clip(foot.0), clip(foot.1));
            if !on_map(foot.0) || !on_map(foot.1) {
                self.legs.push_back((cell, own));
                return;
            }
            let to_foot = dist(fp(self.pos), foot);
            let (t_fugitive, t_self) = (along / speed, to_foot / own);
            self.follow = Some(if t_fugitive < t_self {
                Follow { heading, fast_min: fast(speed * t_self - along, 30.0, own - speed), slow: 22.0 }
            } else {
                Follow { heading: heading + std::f64::consts::PI, fast_min: fast(along - speed * t_self, 200.0, own + speed), slow: 8.0 }
            });
            if to_foot > 0.0 {
                self.legs.push_back((cell, own));
            }
        } else {
            self.legs.push_back((last, own));
            self.follow = Some(Follow { heading, fast_min: fast(speed * to_last / own, 30.0, own - speed), slow: 22.0 });
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Mode {
    /// Follow the A* plan.
    Plan,
    /// Evasive heading; `first` at speed 5 (B3.3/B3.4), then 7.5 until in dense forest.
    Evade { heading: f64, first: bool },
    /// Straight to the closest known hideout.
    Dash,
}

fn fp(p: (i32, i32)) -> (f64, f64) {
    (p.0 as f64, p.1 as f64)
}

fn heading_to(from: (i32, i32), to: (i32, i32)) -> f64 {
    ((to.1 - from.1) as f64).atan2((to.0 - from.0) as f64)
}

/// What the fugitive perceives of its trackers this minute (B2, centred on the fugitive).
struct Sensed {
    seen_heli: bool,
    seen_sp: bool,
    cam_near: bool,
    heli_d: f64,
    sp_d: f64,
}

/// A detection on its way to the trackers: minute, place, the fugitive's estimated velocity.
type Report = (usize, (i32, i32), Option<(f64, f64)>);

/// One episode in progress: the world drawn from its seed, the trackers and the fugitive.
/// The random draws happen in one fixed order (setup, then each minute: perception, trackers'
/// moves, detection, trackers' reaction), so a seed gives one episode.
struct Chase<'a> {
    terrain: &'a Terrain,
    grid: &'a PlanGrid,
    detection_factor: f64,
    trackers: Trackers,
    rng: ChaCha8Rng,
    known: (i32, i32),
    unknown: [(i32, i32); 2],
    start: (i32, i32),
    known_cams: Vec<(i32, i32)>,
    /// Every camera with the forest density at it.
    cameras: Vec<((i32, i32), f64)>,
    /// The search parties, then the helicopters (from index `SEARCH_PARTIES`).
    agents: Vec<Agent>,
    goal: (i32, i32),
    path: VecDeque<(i32, i32)>,
    mode: Mode,
    pos: (i32, i32),
    /// Whether the fugitive felt tracked, the last 200 minutes.
    tracked: VecDeque<bool>,
    detections: Vec<(usize, (i32, i32))>,
    /// Detections the trackers have not yet been told of (`Trackers::report_delay_min`).
    reports: VecDeque<Report>,
}

impl<'a> Chase<'a> {
    /// The world of one seed (B1): hideouts, start, cameras, trackers, the first plan.
    fn new(terrain: &'a Terrain, grid: &'a PlanGrid, seed: u64, detection_factor: f64, trackers: Trackers) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let ki = rng.random_range(0..KNOWN_HIDEOUTS.len());
        let u1 = rng.random_range(0..UNKNOWN_HIDEOUTS.len());
        let mut u2 = rng.random_range(0..UNKNOWN_HIDEOUTS.len() - 1);
        if u2 >= u1 {
            u2 += 1;
        }
        let known = KNOWN_HIDEOUTS[ki];
        let unknown = [UNKNOWN_HIDEOUTS[u1], UNKNOWN_HIDEOUTS[u2]];
        let start = (rng.random_range(2078..SIZE), rng.random_range(2078..SIZE));
        let mut known_cams = world::listed_known_cameras();
        known_cams.push(start);
        known_cams.push(known);
        let cameras = known_cams.iter().chain(world::unknown_cameras().iter()).map(|&p| (p, terrain.density(p.0, p.1))).collect();
        let intercept = trackers.intercept;
        let agent =
            |kind, pos, speed, chase| Agent { kind, pos, speed, legs: VecDeque::new(), follow: None, hover: None, chase, intercept };
        let mut agents: Vec<Agent> = (0..SEARCH_PARTIES)
            .map(|_| agent(Detector::SearchParty, random_free_point(&mut rng), SEARCH_PARTY_SPEED, HelicopterChase::Intercept))
            .collect();
        for _ in 0..trackers.helicopters {
            agents.push(agent(Detector::Helicopter, random_free_point(&mut rng), HELICOPTER_SPEED, trackers.helicopter_chase));
        }
        let goal = *unknown.iter().min_by(|a, b| dist(fp(start), fp(**a)).total_cmp(&dist(fp(start), fp(**b)))).expect("two hideouts");
        let mut path: VecDeque<(i32, i32)> = grid.plan(start, goal).into_iter().collect();
        path.pop_front();
        let (tracked, detections) = (VecDeque::with_capacity(200), vec![(0, start)]);
        Self {
            terrain,
            grid,
            detection_factor,
            trackers,
            rng,
            known,
            unknown,
            start,
            known_cams,
            cameras,
            agents,
            goal,
            path,
            mode: Mode::Plan,
            pos: start,
            tracked,
            detections,
            reports: VecDeque::new(),
        }
    }

    fn step_record(&self, t: usize, speed: f64, detected_by: Option<Detector>) -> Step {
        let helicopter = self.agents.get(SEARCH_PARTIES).map_or((-1, -1), |a| a.pos);
        Step { t, x: self.pos.0, y: self.pos.1, speed, detected_by, helicopter }
    }

    /// What the fugitive sees of the trackers at minute `t` (B2), remembered in `tracked`.
    fn sense(&mut self, t: usize) -> Sensed {
        let (pos, factor) = (self.pos, self.detection_factor);
        let rho = self.terrain.density(pos.0, pos.1);
        let (parties, helis) = self.agents.split_at(SEARCH_PARTIES);
        let heli_d = helis.iter().map(|a| dist(fp(pos), fp(a.pos))).fold(f64::INFINITY, f64::min);
        let rng = &mut self.rng;
        let seen_heli = helicopter_flying(t)
            && helis.iter().any(|a| rng.random::<f64>() < detection_probability(dist(fp(pos), fp(a.pos)), factor * rho * 0.5 * 8.0));
        let sp_d = parties.iter().map(|a| dist(fp(pos), fp(a.pos))).fold(f64::INFINITY, f64::min);
        let seen_sp =
            parties.iter().any(|a| rng.random::<f64>() < detection_probability(dist(fp(pos), fp(a.pos)), factor * rho * 0.75 * 3.0));
        let cam_near = self.known_cams.iter().any(|&c| dist(fp(pos), fp(c)) <= 4.0 * 7.5 * 3.0 + 5.0);
        if self.tracked.len() == 200 {
            self.tracked.pop_front();
        }
        self.tracked.push_back(seen_heli || seen_sp || cam_near);
        Sensed { seen_heli, seen_sp, cam_near, heli_d, sp_d }
    }

    /// The fugitive's policy (B3): when to dash for the known hideout, when to evade.
    fn decide(&mut self, e: &Sensed) {
        let last_n = |n: usize| self.tracked.iter().rev().take(n).filter(|&&b| b).count();
        let dense_here = self.terrain.is_dense(self.pos.0, self.pos.1);
        if self.mode == Mode::Dash {
            return;
        }
        if (e.cam_near && e.seen_heli && e.seen_sp) || (e.seen_heli && e.seen_sp && last_n(200) > 50) || last_n(200) > 180 {
            self.mode = Mode::Dash;
        } else if self.mode == Mode::Plan {
            let heli_threat = e.seen_heli && last_n(10) >= 7 && !(e.heli_d > 100.0 || (dense_here && e.heli_d > 50.0));
            let threat = heli_threat || (e.seen_sp && last_n(10) >= 7 && !(e.sp_d > 50.0 || (dense_here && e.sp_d > 20.0)));
            if threat {
                let target = nearest_dense_patch(self.terrain, self.pos).unwrap_or((1500, 1500));
                self.mode = Mode::Evade { heading: heading_to(self.pos, target), first: true };
            }
        }
    }

    /// Speed and heading of this minute's move in the current mode (B3.1–B3.4).
    fn steer(&mut self) -> (f64, f64) {
        let pos = self.pos;
        match self.mode {
            Mode::Plan => {
                while self.path.front() == Some(&pos) {
                    self.path.pop_front();
                }
                self.path.front().map_or((0.0, 0.0), |&w| (dist(fp(pos), fp(w)).min(FUGITIVE_MAX_SPEED), heading_to(pos, w)))
            }
            Mode::Evade { heading, first } => {
                if self.terrain.is_dense(pos.0, pos.1) && !first {
                    // Hidden: head for the other unknown hideout, on a new plan.
                    self.goal = if self.goal == self.unknown[0] { self.unknown[1] } else { self.unknown[0] };
                    self.path = self.grid.plan(pos, self.goal).into_iter().collect();
                    self.path.pop_front();
                    self.mode = Mode::Plan;
                    (1.0_f64.min(dist(fp(pos), fp(self.goal))), heading_to(pos, self.goal))
                } else {
                    self.mode = Mode::Evade { heading, first: false };
                    (if first { 5.0 } else { FUGITIVE_MAX_SPEED }, avoid_mountain(pos, heading))
                }
            }
            // There is one known hideout, so it is the closest.
            Mode::Dash => (FUGITIVE_MAX_SPEED.min(dist(fp(pos), fp(self.known))), avoid_mountain(pos, heading_to(pos, self.known))),
        }
    }

    /// Detection of the fugitive moving at `speed` (B2): cameras, then the helicopter, then the
    /// search parties.
    fn detect(&mut self, t: usize, speed: f64) -> Option<Detector> {
        let (pos, factor) = (self.pos, self.detection_factor);
        for &(c, rho_c) in &self.cameras {
            if self.rng.random::<f64>()
                < detection_probability(dist(fp(pos), fp(c)), detection_radius(factor, rho_c, Detector::Camera, speed))
            {
                return Some(Detector::Camera);
            }
        }
        let mut by = None;
        for a in &self.agents {
            if by.is_some() {
                break;
            }
            if a.kind == Detector::Helicopter && !helicopter_flying(t) {
                continue;
            }
            let r = detection_radius(factor, self.terrain.density(a.pos.0, a.pos.1), a.kind, speed);
            if self.rng.random::<f64>() < detection_probability(dist(fp(pos), fp(a.pos)), r) {
                by = Some(a.kind);
            }
        }
        by
    }

    /// The trackers react to a detection at minute `t`, with the fugitive's velocity from the
    /// previous detection once there are three.
    fn on_detection(&mut self, t: usize) {
        let pos = self.pos;
        let prev = self.detections.last().copied();
        self.detections.push((t, pos));
        let velocity =
            prev.filter(|&(tp, _)| t > tp).map(|(tp, p)| ((pos.0 - p.0) as f64 / (t - tp) as f64, (pos.1 - p.1) as f64 / (t - tp) as f64));
        let velocity = if self.detections.len() > 2 { velocity } else { None };
        self.reports.push_back((t, pos, velocity));
    }

    /// The trackers act on the detections reported by the end of minute `t`.
    fn deliver_reports(&mut self, t: usize) {
        while let Some(&(t0, pos, velocity)) = self.reports.front() {
            if t0 + self.trackers.report_delay_min > t {
                break;
            }
            self.reports.pop_front();
            for a in self.agents.iter_mut() {
                a.on_detection(pos, velocity, &mut self.rng);
            }
        }
    }

    /// One minute (B2–B5): perceive, decide, move, the trackers move, detection. The step.
    fn minute(&mut self, t: usize) -> Step {
        let sensed = self.sense(t);
        self.decide(&sensed);
        let (speed, heading) = self.steer();
        let next = (clip(self.pos.0 as f64 + speed * heading.cos()), clip(self.pos.1 as f64 + speed * heading.sin()));
        if !in_mountain(next.0, next.1) {
            self.pos = next;
        }
        // The trackers move (the helicopter only while its battery lasts).
        for a in self.agents.iter_mut() {
            if a.kind == Detector::Helicopter && !helicopter_flying(t) {
                continue;
            }
            a.step(&mut self.rng);
        }
        let by = self.detect(t, speed);
        if by.is_some() {
            self.on_detection(t);
        }
        self.deliver_reports(t);
        self.step_record(t, speed, by)
    }
}

/// Simulates one episode (B1–B5). `grid` is the planning grid of `terrain`.
pub fn simulate(terrain: &Terrain, grid: &PlanGrid, seed: u64, detection_factor: f64, trackers: Trackers) -> Episode {
    let mut chase = Chase::new(terrain, grid, seed, detection_factor, trackers);
    let mut steps = vec![chase.step_record(0, 0.0, None)];
    for t in 1..=MAX_STEPS {
        steps.push(chase.minute(t));
        if at_hideout(chase.pos, &[chase.known, chase.unknown[0], chase.unknown[1]]) {
            break;
        }
    }
    Episode { seed, detection_factor, start: chase.start, known_hideout: chase.known, unknown_hideouts: chase.unknown, steps }
}

/// The nearest cell within ±250 whose 6 × 6 neighbourhood has at least 18 dense values (B3.3),
/// searched on a 10-cell lattice.
fn nearest_dense_patch(terrain: &Terrain, pos: (i32, i32)) -> Option<(i32, i32)> {
    let mut best: Option<((i32, i32), i32)> = None;
    for dx in (-250..=250).step_by(10) {
        for dy in (-250..=250).step_by(10) {
            let (x, y) = (pos.0 + dx, pos.1 + dy);
            if !(0..SIZE).contains(&x) || !(0..SIZE).contains(&y) || in_mountain(x, y) {
                continue;
            }
            let d2 = dx * dx + dy * dy;
            if best.is_some_and(|(_, b)| b <= d2) {
                continue;
            }
            let dense = (0..6).flat_map(|i| (0..6).map(move |j| (i, j))).filter(|&(i, j)| terrain.is_dense(x + i - 3, y + j - 3)).count();
            if dense >= 18 {
                best = Some(((x, y), d2));
            }
        }
    }
    best.map(|b| b.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn detection_is_certain_inside_r_half_at_2r_and_zero_beyond_3r() {
        let r = detection_radius(4.0, 1.0, Detector::Camera, 7.5);
        assert_eq!(r, 30.0);
        assert_eq!(detection_probability(r * 0.99, r), 1.0);
        assert!((detection_probability(2.0 * r, r) - 0.5).abs() < 1e-12);
        assert!(detection_probability(3.0 * r, r).abs() < 1e-12);
        assert_eq!(detection_probability(3.0 * r + 0.01, r), 0.0);
        // Forest at the detector shrinks the radius; a standing fugitive is never seen.
        assert_eq!(detection_radius(4.0, 0.25, Detector::Camera, 7.5), 7.5);
        assert_eq!(detection_radius(4.0, 1.0, Detector::SearchParty, 7.5), 22.5);
        assert_eq!(detection_radius(4.0, 1.0, Detector::Helicopter, 7.5), 15.0);
        assert_eq!(detection_probability(1.0, detection_radius(7.0, 1.0, Detector::Camera, 0.0)), 0.0);
    }

    #[test]
    fn helicopter_is_grounded_forty_minutes_of_every_240() {
        let flying: Vec<bool> = (0..480).map(helicopter_flying).collect();
        assert_eq!(flying.iter().filter(|&&f| !f).count(), 80);
        assert!(flying[199] && !flying[200] && !flying[239] && flying[240]);
    }

    #[test]
    fn evader_avoids_the_mountain_reaches_a_hideout_and_episodes_repeat_by_seed() {
        let terrain = Terrain::uniform(0.8);
        let grid = PlanGrid::new(&terrain);
        let mut reached = 0;
        for seed in 0..6 {
            let e = simulate(&terrain, &grid, seed, 4.0, Trackers::default());
            assert!(e.steps.iter().all(|s| !in_mountain(s.x, s.y)), "seed {seed} entered the mountain");
            assert!(
                e.steps
                    .windows(2)
                    .all(|w| dist((w[0].x as f64, w[0].y as f64), (w[1].x as f64, w[1].y as f64)) <= FUGITIVE_MAX_SPEED + 1.0),
                "seed {seed}: a step longer than the top speed"
            );
            if e.reached_hideout() {
                reached += 1;
            } else {
                assert_eq!(e.steps.len(), MAX_STEPS + 1, "seed {seed} stopped before a hideout and before the time limit");
            }
            let again = simulate(&terrain, &grid, seed, 4.0, Trackers::default());
            assert_eq!(again.steps, e.steps, "seed {seed} is not reproducible");
        }
        assert!(reached >= 5, "only {reached} of 6 episodes reached a hideout");
    }

    #[test]
    fn a_pursuing_helicopter_hovers_over_a_detection_once_it_is_reported() {
        let terrain = Terrain::uniform(0.8);
        let grid = PlanGrid::new(&terrain);
        let trackers = Trackers { helicopters: 2, helicopter_chase: HelicopterChase::Pursue, report_delay_min: 2, ..Trackers::default() };
        let mut chase = Chase::new(&terrain, &grid, 7, 4.0, trackers);
        assert_eq!(chase.agents.len(), SEARCH_PARTIES + 2);
        chase.pos = (1200, 600);
        chase.on_detection(10);
        for t in [10, 11] {
            chase.deliver_reports(t);
            assert!(chase.agents.iter().all(|a| a.hover.is_none()), "told at minute {t}, before the delay");
        }
        chase.deliver_reports(12);
        for a in &chase.agents {
            let want = (a.kind == Detector::Helicopter).then_some((1200, 600));
            assert_eq!(a.hover, want, "{:?}", a.kind);
        }
        // It flies there at its own speed, then stays put.
        let heli = &mut chase.agents[SEARCH_PARTIES];
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        for _ in 0..40 {
            heli.step(&mut rng);
        }
        assert_eq!(heli.pos, (1200, 600));
    }

    #[test]
    fn the_reference_intercept_meets_a_fugitive_it_is_ahead_of_and_chases_one_it_is_behind() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let tracker = |kind: Detector, pos, speed| Agent {
            kind,
            pos,
            speed,
            legs: VecDeque::new(),
            follow: None,
            hover: None,
            chase: HelicopterChase::Intercept,
            intercept: Intercept::Phased,
        };
        // The fugitive was seen at (1000, 1000) heading east at 7.5 cells/min.
        let (last, v) = ((1000, 1000), Some((7.5, 0.0)));
        // A helicopter ahead reaches the foot (1500, 1000) long before the fugitive: it meets it,
        // flying west, first at full speed until 200 cells of gap are left, then at 8.
        let mut heli = tracker(Detector::Helicopter, (1500, 1300), HELICOPTER_SPEED);
        heli.on_detection(last, v, &mut rng);
        assert_eq!(heli.legs.front().map(|l| l.0), Some((1500, 1000)));
        let f = heli.follow.expect("a meet phase");
        assert!((f.heading.cos() + 1.0).abs() < 1e-9 && f.slow == 8.0, "{f:?}");
        let t_self = 300.0 / HELICOPTER_SPEED;
        assert!((f.fast_min - ((500.0 - 7.5 * t_self - 200.0) / (HELICOPTER_SPEED + 7.5) - 1.0)).abs() < 1e-9, "{f:?}");
        // Three minutes to the foot, one to turn, two at full speed (1.1 minutes: the reference
        // flies whole minutes while any is left), then one at 8.
        for _ in 0..7 {
            heli.step(&mut rng);
        }
        assert_eq!(heli.pos, (1500 - 2 * 127 - 8, 1000));
        // A search party ahead but slow: the fugitive passes the foot first, so it chases east.
        let mut party = tracker(Detector::SearchParty, (1100, 1400), SEARCH_PARTY_SPEED);
        party.on_detection(last, v, &mut rng);
        let f = party.follow.expect("a chase phase");
        assert!((f.heading.cos() - 1.0).abs() < 1e-9 && f.slow == 22.0 && f.fast_min == 0.0, "{f:?}");
        // Behind the fugitive: to the detection, then along the line.
        let mut behind = tracker(Detector::Helicopter, (600, 1000), HELICOPTER_SPEED);
        behind.on_detection(last, v, &mut rng);
        assert_eq!(behind.legs.front().map(|l| l.0), Some(last));
        assert!((behind.follow.expect("a chase").heading).abs() < 1e-9);
        // Within one step: straight there, no line to follow (a spiral starts on arrival).
        let mut near = tracker(Detector::Helicopter, (1050, 1050), HELICOPTER_SPEED);
        near.on_detection(last, v, &mut rng);
        assert!(near.follow.is_none() && near.legs.front().map(|l| l.0) == Some(last));
    }

    #[test]
    fn the_trackers_settings_move_the_detection_rate_as_they_should() {
        let terrain = Terrain::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("data/prisoner/forest.png")).unwrap();
        let grid = PlanGrid::new(&terrain);
        let rate =
            |trackers: Trackers| (0..60).map(|seed| simulate(&terrain, &grid, seed, 4.0, trackers).detection_rate()).sum::<f64>() / 60.0;
        let simplified = Trackers { intercept: Intercept::Simplified, ..Trackers::default() };
        let pursue = Trackers { helicopters: 2, helicopter_chase: HelicopterChase::Pursue, ..simplified };
        let (base, phased, hovering, late) =
            (rate(simplified), rate(Trackers::default()), rate(pursue), rate(Trackers { report_delay_min: 2, ..pursue }));
        // The reference's chase and meet phases keep trackers on the fugitive's line longer.
        assert!(phased > base + 0.05, "phased {phased:.3} against simplified {base:.3}");
        assert!(hovering > base + 0.1, "pursuit {hovering:.3} against intercept {base:.3}");
        assert!(late < hovering - 0.1, "two minutes late {late:.3} against at once {hovering:.3}");
    }

    #[test]
    fn plans_prefer_dense_forest() {
        let mut terrain = Terrain::uniform(1.0);
        // A dense corridor along y = 1000 from x = 200 to 2200.
        for x in (200..2200).step_by(40) {
            terrain.paint(x, 1000, 40, 0.25);
        }
        let grid = PlanGrid::new(&terrain);
        let path = grid.plan((200, 1000), (2200, 1000));
        let dense = path.iter().filter(|p| terrain.is_dense(p.0, p.1)).count();
        assert!(dense as f64 >= 0.8 * path.len() as f64, "{dense} of {} waypoints in the dense corridor", path.len());
        let detour = grid.plan((200, 400), (2200, 400));
        assert!(detour.iter().any(|p| (p.1 - 1000).abs() < 60), "a path 600 cells off the corridor should detour through it: {detour:?}");
    }
}
