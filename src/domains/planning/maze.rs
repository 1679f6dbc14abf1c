//! The three D4RL Maze2D layouts and the point mass that moves in them (reference Part A1–A2).
//!
//! Coordinates are D4RL's qpos: (row, column) of the layout string, cell (i, j) at the integer
//! point (i, j). Walls sit 0.2 off those points (the MJCF's body offset): wall cell (w, h) is the
//! square [w − 0.7, w + 0.3] × [h − 0.7, h + 0.3]. Reward, reset and goals use the integer points.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// A Maze2D layout (serde names as in the config files and metric rows).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MazeKind {
    Umaze,
    Medium,
    Large,
}

impl MazeKind {
    pub const ALL: [MazeKind; 3] = [MazeKind::Umaze, MazeKind::Medium, MazeKind::Large];

    pub fn name(self) -> &'static str {
        match self {
            MazeKind::Umaze => "umaze",
            MazeKind::Medium => "medium",
            MazeKind::Large => "large",
        }
    }

    /// The layout string (D4RL `maze_model.py`; `#` wall, `O` free, `G` the fixed goal).
    pub fn layout(self) -> &'static str {
        match self {
            MazeKind::Umaze => "#####\n#GOO#\n###O#\n#OOO#\n#####",
            MazeKind::Medium => "########\n#OO##OO#\n#OO#OOO#\n##OOO###\n#OO#OOO#\n#O#OO#O#\n#OOO#OG#\n########",
            MazeKind::Large => "############\n#OOOO#OOOOO#\n#O##O#O#O#O#\n#OOOOOO#OOO#\n#O####O###O#\n#OO#O#OOOOO#\n##O#O#O#O###\n#OO#OOO#OGO#\n############",
        }
    }

    /// Episode length of the v1 environments (D4RL registration).
    pub fn episode_steps(self) -> usize {
        match self {
            MazeKind::Umaze => 300,
            MazeKind::Medium => 600,
            MazeKind::Large => 800,
        }
    }

    /// (ref_min, ref_max) of the normalised score, sparse v1 (D4RL `infos.py`).
    pub fn reference_returns(self) -> (f64, f64) {
        match self {
            MazeKind::Umaze => (23.85, 161.86),
            MazeKind::Medium => (13.13, 277.39),
            MazeKind::Large => (6.7, 273.99),
        }
    }

    /// Transitions in the released v1 dataset.
    pub fn d4rl_stream_steps(self) -> usize {
        match self {
            MazeKind::Umaze => 1_000_000,
            MazeKind::Medium => 2_000_000,
            MazeKind::Large => 4_000_000,
        }
    }

    /// Diffuser's planning horizon and diffusion steps (DIFF-cfg).
    pub fn horizon(self) -> usize {
        match self {
            MazeKind::Umaze => 128,
            MazeKind::Medium => 256,
            MazeKind::Large => 384,
        }
    }
    pub fn diffusion_steps(self) -> usize {
        match self {
            MazeKind::Umaze => 64,
            MazeKind::Medium | MazeKind::Large => 256,
        }
    }
}

pub const RADIUS: f64 = 0.1;
pub const DT: f64 = 0.01;
/// v' = A·v + B·u per axis: MuJoCo's Euler step with joint damping 1 integrated implicitly,
/// mass 4.18879 kg, gear 100 (reference A2).
pub const VEL_DECAY: f64 = 0.997618;
pub const ACTION_GAIN: f64 = 0.238164;
pub const MAX_SPEED: f64 = 5.0;
/// Sparse reward radius around the goal.
pub const GOAL_RADIUS: f64 = 0.5;

/// A parsed layout.
#[derive(Debug, Clone)]
pub struct Maze {
    pub kind: MazeKind,
    pub rows: usize,
    pub cols: usize,
    wall: Vec<bool>,
    /// The `G` cell (row, col).
    pub goal: (usize, usize),
    /// Free cells (O and G) in row-major order.
    pub free: Vec<(usize, usize)>,
}

/// Position and velocity (qpos, qvel); `obs()` is D4RL's 4-vector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct State {
    pub pos: [f64; 2],
    pub vel: [f64; 2],
}

impl State {
    pub fn obs(&self) -> [f64; 4] {
        [self.pos[0], self.pos[1], self.vel[0], self.vel[1]]
    }
}

/// One episode under way: the ball's state, the steps taken, the return so far and the first
/// step after which the ball lay in the goal's disc. [`Maze::rollout`] drives one to the end; a
/// closed-loop planner steps many side by side between its plans.
#[derive(Debug, Clone, Copy)]
pub struct EpisodeRun {
    pub state: State,
    pub t: usize,
    pub ret: f64,
    pub first: Option<usize>,
}

impl EpisodeRun {
    pub fn new(start: State) -> Self {
        Self { state: start, t: 0, ret: 0.0, first: None }
    }

    /// One control step toward `goal` under action `a`.
    pub fn step(&mut self, maze: &Maze, goal: [f64; 2], a: [f64; 2]) {
        maze.step(&mut self.state, a);
        self.t += 1;
        let r = Maze::reward(self.state.pos, goal);
        if r > 0.0 && self.first.is_none() {
            self.first = Some(self.t);
        }
        self.ret += r;
    }
}

impl Maze {
    pub fn new(kind: MazeKind) -> Self {
        let lines: Vec<&str> = kind.layout().lines().collect();
        let (rows, cols) = (lines.len(), lines[0].len());
        let mut wall = vec![false; rows * cols];
        let (mut goal, mut free) = ((0, 0), Vec::new());
        for (i, l) in lines.iter().enumerate() {
            for (j, c) in l.bytes().enumerate() {
                match c {
                    b'#' => wall[i * cols + j] = true,
                    b'G' => {
                        goal = (i, j);
                        free.push((i, j));
                    }
                    _ => free.push((i, j)),
                }
            }
        }
        Self { kind, rows, cols, wall, goal, free }
    }

    /// Whether cell (i, j) is a wall; outside the layout counts as wall.
    pub fn is_wall(&self, i: i64, j: i64) -> bool {
        i < 0 || j < 0 || i >= self.rows as i64 || j >= self.cols as i64 || self.wall[i as usize * self.cols + j as usize]
    }

    pub fn goal_point(&self) -> [f64; 2] {
        [self.goal.0 as f64, self.goal.1 as f64]
    }

    /// D4RL's `reset_model`: a uniform free cell + U(−0.1, 0.1) per axis, velocity N(0, 0.1²).
    pub fn reset(&self, rng: &mut ChaCha8Rng) -> State {
        let (i, j) = self.free[rng.random_range(0..self.free.len())];
        let n = crate::engine::models::noise::randn(rng, 2);
        State {
            pos: [i as f64 + rng.random_range(-0.1..0.1), j as f64 + rng.random_range(-0.1..0.1)],
            vel: [0.1 * n[0] as f64, 0.1 * n[1] as f64],
        }
    }

    /// D4RL's `set_target()`: a uniform free cell + U(−0.1, 0.1) per axis.
    pub fn random_target(&self, rng: &mut ChaCha8Rng) -> [f64; 2] {
        let (i, j) = self.free[rng.random_range(0..self.free.len())];
        [i as f64 + rng.random_range(-0.1..0.1), j as f64 + rng.random_range(-0.1..0.1)]
    }

    /// One control step: clip the action to [−1, 1] and the velocity to ±5 (before the step, as
    /// `MazeEnv.step`), integrate, then resolve wall contacts.
    pub fn step(&self, s: &mut State, u: [f64; 2]) {
        for a in 0..2 {
            let u = if u[a].is_finite() { u[a].clamp(-1.0, 1.0) } else { 0.0 };
            let v = s.vel[a].clamp(-MAX_SPEED, MAX_SPEED);
            s.vel[a] = VEL_DECAY * v + ACTION_GAIN * u;
            s.pos[a] += DT * s.vel[a];
        }
        self.resolve_contacts(s);
    }

    /// Hard, frictionless contacts (the MuJoCo soft contact's stand-in): the ball is pushed out of
    /// every wall square it overlaps along the normal from the square's closest point, and the
    /// velocity loses its component into the wall (never gains speed). A step moves at most
    /// ~0.052 < the radius, so the centre never crosses into a square: no tunnelling.
    fn resolve_contacts(&self, s: &mut State) {
        for _ in 0..4 {
            let mut moved = false;
            let (ci, cj) = ((s.pos[0] + 0.7).floor() as i64, (s.pos[1] + 0.7).floor() as i64);
            for wi in ci - 1..=ci + 1 {
                for wj in cj - 1..=cj + 1 {
                    if !self.is_wall(wi, wj) {
                        continue;
                    }
                    let lo = [wi as f64 - 0.7, wj as f64 - 0.7];
                    let c = [s.pos[0].clamp(lo[0], lo[0] + 1.0), s.pos[1].clamp(lo[1], lo[1] + 1.0)];
                    let d = [s.pos[0] - c[0], s.pos[1] - c[1]];
                    let dist = (d[0] * d[0] + d[1] * d[1]).sqrt();
                    if dist >= RADIUS {
                        continue;
                    }
                    let n = if dist > 1e-12 {
                        [d[0] / dist, d[1] / dist]
                    } else {
                        // Centre inside the square (unreachable by the dynamics): leave by the nearest face.
                        let pen = [s.pos[0] - lo[0], lo[0] + 1.0 - s.pos[0], s.pos[1] - lo[1], lo[1] + 1.0 - s.pos[1]];
                        let k = (0..4).min_by(|&a, &b| pen[a].total_cmp(&pen[b])).unwrap_or(0);
                        [[-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]][k]
                    };
                    s.pos = [c[0] + n[0] * RADIUS, c[1] + n[1] * RADIUS];
                    let vn = s.vel[0] * n[0] + s.vel[1] * n[1];
                    if vn < 0.0 {
                        s.vel = [s.vel[0] - vn * n[0], s.vel[1] - vn * n[1]];
                    }
                    moved = true;
                }
            }
            if !moved {
                break;
            }
        }
    }

    /// One episode of this maze's length from `start` under `action(t, state)`: the return
    /// against `goal` and the first step after which the ball lay in the goal's disc;
    /// `on_step` sees every post-step state (the expert and a followed plan share this loop).
    pub fn rollout(
        &self,
        start: State,
        goal: [f64; 2],
        mut action: impl FnMut(usize, &State) -> [f64; 2],
        mut on_step: impl FnMut(&State),
    ) -> (f64, Option<usize>) {
        let mut run = EpisodeRun::new(start);
        for t in 0..self.kind.episode_steps() {
            let a = action(t, &run.state);
            run.step(self, goal, a);
            on_step(&run.state);
        }
        (run.ret, run.first)
    }

    /// Sparse reward of a post-step position.
    pub fn reward(pos: [f64; 2], target: [f64; 2]) -> f64 {
        if ((pos[0] - target[0]).powi(2) + (pos[1] - target[1]).powi(2)).sqrt() <= GOAL_RADIUS {
            1.0
        } else {
            0.0
        }
    }

    /// Distance from the ball's centre to the nearest wall square (negative inside one).
    pub fn clearance(&self, p: [f64; 2]) -> f64 {
        let mut best = f64::INFINITY;
        for wi in 0..self.rows as i64 {
            for wj in 0..self.cols as i64 {
                if !self.is_wall(wi, wj) {
                    continue;
                }
                let lo = [wi as f64 - 0.7, wj as f64 - 0.7];
                let dx = (lo[0] - p[0]).max(p[0] - lo[0] - 1.0).max(0.0);
                let dy = (lo[1] - p[1]).max(p[1] - lo[1] - 1.0).max(0.0);
                let inside = dx == 0.0 && dy == 0.0;
                let d = if inside {
                    -(p[0] - lo[0]).min(lo[0] + 1.0 - p[0]).min(p[1] - lo[1]).min(lo[1] + 1.0 - p[1])
                } else {
                    (dx * dx + dy * dy).sqrt()
                };
                best = best.min(d);
            }
        }
        best
    }

    /// Normalised score of an episode's return (×100, D4RL's `get_normalized_score`).
    pub fn score(&self, ret: f64) -> f64 {
        let (lo, hi) = self.kind.reference_returns();
        100.0 * (ret - lo) / (hi - lo)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn layouts_have_the_documented_sizes_and_goals() {
        for (k, free, goal, dims) in
            [(MazeKind::Umaze, 7, (1, 1), (5, 5)), (MazeKind::Medium, 26, (6, 6), (8, 8)), (MazeKind::Large, 46, (7, 9), (9, 12))]
        {
            let m = Maze::new(k);
            assert_eq!(m.free.len(), free, "{k:?}");
            assert_eq!(m.goal, goal);
            assert_eq!((m.rows, m.cols), dims);
        }
    }

    /// Drives the ball from `start` at full thrust `u` for `steps` and returns every state.
    fn push(m: &Maze, start: [f64; 2], vel: [f64; 2], u: [f64; 2], steps: usize) -> Vec<State> {
        let mut s = State { pos: start, vel };
        (0..steps)
            .map(|_| {
                m.step(&mut s, u);
                s
            })
            .collect()
    }

    #[test]
    fn walls_stop_the_ball_in_every_direction_and_at_corners_without_adding_energy() {
        let m = Maze::new(MazeKind::Umaze);
        // Free cell (1, 2): walls above (row 0), below (row 2, col 2) — and free to the sides.
        for (u, name) in [
            ([-1.0, 0.0], "up"),
            ([1.0, 0.0], "down"),
            ([0.0, -1.0], "left (along row 1 to the wall at col 0)"),
            ([0.0, 1.0], "right (to the wall at col 4)"),
            ([-1.0, -1.0], "corner"),
            ([1.0, 1.0], "corner"),
        ] {
            let states = push(&m, [1.0, 2.0], [0.0, 0.0], u, 3000);
            let mut speed_before = 0.0f64;
            for s in &states {
                assert!(m.clearance(s.pos) >= RADIUS - 1e-9, "{name}: the ball overlaps a wall at {:?}", s.pos);
                let speed = (s.vel[0].powi(2) + s.vel[1].powi(2)).sqrt();
                assert!(speed <= speed_before.max(MAX_SPEED) * VEL_DECAY + ACTION_GAIN * 2f64.sqrt() + 1e-9, "{name}: speed jumped");
                speed_before = speed;
            }
            let last = states.last().unwrap();
            assert!(
                last.vel[0].abs() < 0.5 && last.vel[1].abs() < 0.5,
                "{name}: pressed against a wall it must be at rest, got {:?}",
                last.vel
            );
        }
    }

    #[test]
    fn a_wall_never_returns_more_speed_than_the_ball_brought() {
        let m = Maze::new(MazeKind::Medium);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for _ in 0..200 {
            let mut s = m.reset(&mut rng);
            s.vel = [rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0)];
            for _ in 0..200 {
                let before = s;
                m.step(&mut s, [0.0, 0.0]);
                let free = {
                    let v = [VEL_DECAY * before.vel[0].clamp(-5.0, 5.0), VEL_DECAY * before.vel[1].clamp(-5.0, 5.0)];
                    (v[0] * v[0] + v[1] * v[1]).sqrt()
                };
                let got = (s.vel[0].powi(2) + s.vel[1].powi(2)).sqrt();
                assert!(got <= free + 1e-12, "energy gained from a wall: {got} > {free}");
                assert!(m.clearance(s.pos) >= RADIUS - 1e-9, "no tunnelling at {:?}", s.pos);
            }
        }
    }

    #[test]
    fn reset_lands_in_free_space_and_the_score_is_d4rls() {
        let m = Maze::new(MazeKind::Large);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..500 {
            let s = m.reset(&mut rng);
            assert!(m.clearance(s.pos) > RADIUS);
        }
        assert!((m.score(273.99) - 100.0).abs() < 1e-9 && m.score(6.7).abs() < 1e-9);
        assert_eq!(Maze::reward([7.3, 9.3], m.goal_point()), 1.0);
        assert_eq!(Maze::reward([7.4, 9.4], m.goal_point()), 0.0);
    }
}
