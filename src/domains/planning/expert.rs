//! D4RL's expert (reference A3): Q-iteration over the layout's grid gives waypoints, a PD
//! controller (gains 10 / −1) follows them; the dataset is one continuous stream in which the
//! goal is re-drawn on arrival and the ball is never reset.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::maze::{Maze, State};

/// Grid actions in D4RL's order (ties go to the lowest index): NOOP, UP, DOWN, LEFT, RIGHT as
/// (row, col) deltas.
const MOVES: [(i64, i64); 5] = [(0, 0), (0, -1), (0, 1), (-1, 0), (1, 0)];
const Q_ITERATIONS: usize = 50;
const DISCOUNT: f64 = 0.99;
const P_GAIN: f64 = 10.0;
const D_GAIN: f64 = -1.0;
const SOLVE_THRESH: f64 = 0.1;
const VEL_THRESH: f64 = 0.1;

fn gridify(p: [f64; 2]) -> (i64, i64) {
    (p[0].round() as i64, p[1].round() as i64)
}

/// The controller's test that the ball at `pos` has reached `goal` (its speed test always holds
/// at the speed limit).
pub fn reached(pos: [f64; 2], goal: [f64; 2]) -> bool {
    let g = gridify(goal);
    ((pos[0] - g.0 as f64).powi(2) + (pos[1] - g.1 as f64).powi(2)).sqrt() < SOLVE_THRESH
}

/// Hard-max Q-iteration towards `target` (reward 1 for being in it), then the greedy rollout from
/// `start` (≤ 100 moves): the cells visited after `start`, the target's last.
pub fn grid_path(maze: &Maze, start: (i64, i64), target: (i64, i64)) -> Vec<(i64, i64)> {
    let (r, c) = (maze.rows as i64, maze.cols as i64);
    let idx = |p: (i64, i64)| (p.0 * c + p.1) as usize;
    let next = |p: (i64, i64), a: usize| {
        let q = (p.0 + MOVES[a].0, p.1 + MOVES[a].1);
        if maze.is_wall(q.0, q.1) {
            p
        } else {
            q
        }
    };
    let n = (r * c) as usize;
    let mut v = vec![0.0f64; n];
    let cells: Vec<(i64, i64)> = (0..r).flat_map(|i| (0..c).map(move |j| (i, j))).filter(|&(i, j)| !maze.is_wall(i, j)).collect();
    let q_of = |v: &[f64], p: (i64, i64), a: usize| (if p == target { 1.0 } else { 0.0 }) + DISCOUNT * v[idx(next(p, a))];
    for _ in 0..Q_ITERATIONS {
        let mut nv = vec![0.0f64; n];
        for &p in &cells {
            nv[idx(p)] = (0..5).map(|a| q_of(&v, p, a)).fold(f64::NEG_INFINITY, f64::max);
        }
        v = nv;
    }
    let mut path = Vec::new();
    let mut s = start;
    for _ in 0..100 {
        let mut best = 0;
        for a in 1..5 {
            if q_of(&v, s, a) > q_of(&v, s, best) {
                best = a;
            }
        }
        s = next(s, best);
        path.push(s);
        if s == target {
            break;
        }
    }
    path
}

/// Moves on the expert's grid path from the cell of `from` to the cell of `to` (0 in the same
/// cell): how far apart a start and a goal are through the maze.
pub fn maze_moves(maze: &Maze, from: [f64; 2], to: [f64; 2]) -> usize {
    let (a, b) = (gridify(from), gridify(to));
    if a == b {
        0
    } else {
        grid_path(maze, a, b).len()
    }
}

/// D4RL's `WaypointController`.
pub struct WaypointController {
    target: Option<(i64, i64)>,
    waypoints: Vec<[f64; 2]>,
    idx: usize,
    prev: [f64; 2],
}

impl Default for WaypointController {
    fn default() -> Self {
        Self { target: None, waypoints: vec![], idx: 0, prev: [0.0, 0.0] }
    }
}

impl WaypointController {
    fn replan(&mut self, maze: &Maze, pos: [f64; 2], target: (i64, i64), rng: &mut ChaCha8Rng) {
        let path = grid_path(maze, gridify(pos), target);
        self.waypoints = path
            .iter()
            .map(|&(i, j)| {
                if (i, j) == target {
                    [i as f64, j as f64]
                } else {
                    [i as f64 - 0.2 * rng.random::<f64>(), j as f64 - 0.2 * rng.random::<f64>()]
                }
            })
            .collect();
        self.idx = 0;
        self.target = Some(target);
        let g = gridify(pos);
        self.prev = [g.0 as f64, g.1 as f64];
    }

    /// (action, done): done once within 0.1 of the gridified target.
    pub fn action(&mut self, maze: &Maze, s: &State, target: [f64; 2], rng: &mut ChaCha8Rng) -> ([f64; 2], bool) {
        let t = gridify(target);
        if self.target != Some(t) {
            self.replan(maze, s.pos, t, rng);
        }
        let tp = [t.0 as f64, t.1 as f64];
        let dist = |a: [f64; 2], b: [f64; 2]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
        let vel_norm = dist(self.prev, s.pos);
        let not_solved = !reached(s.pos, target) || vel_norm >= VEL_THRESH;
        let wp = if not_solved { self.waypoints.get(self.idx).copied().unwrap_or(tp) } else { tp };
        let a = [0, 1].map(|k| (P_GAIN * (wp[k] - s.pos[k]) + D_GAIN * s.vel[k]).clamp(-1.0, 1.0));
        if not_solved && dist(s.pos, wp) < SOLVE_THRESH && vel_norm < VEL_THRESH && self.idx + 1 < self.waypoints.len() {
            self.idx += 1;
        }
        self.prev = s.pos;
        (a, !not_solved)
    }
}

/// The recorded stream: observation [x, y, vx, vy], action, and the goal being pursued.
#[derive(Debug, Clone, Default)]
pub struct Stream {
    pub obs: Vec<[f64; 4]>,
    pub act: Vec<[f64; 2]>,
    pub goal: Vec<[f64; 2]>,
}

/// `generate_maze2d_datasets.py`: `steps` transitions of the expert with goals re-drawn on
/// arrival (or after `episode_steps`); as the script, the observation is not advanced on the
/// step that finishes a goal (the next record repeats it while the ball has moved on).
pub fn generate(maze: &Maze, steps: usize, rng: &mut ChaCha8Rng) -> Stream {
    let mut target = maze.random_target(rng);
    let mut state = maze.reset(rng);
    let mut recorded = state;
    let mut ctl = WaypointController::default();
    let mut out = Stream { obs: Vec::with_capacity(steps), act: Vec::with_capacity(steps), goal: Vec::with_capacity(steps) };
    let mut ts = 0;
    for _ in 0..steps {
        let (a, mut done) = ctl.action(maze, &recorded, target, rng);
        if ts >= maze.kind.episode_steps() {
            done = true;
        }
        out.obs.push(recorded.obs());
        out.act.push(a);
        out.goal.push(target);
        maze.step(&mut state, a);
        if done {
            target = maze.random_target(rng);
            ts = 0;
        } else {
            recorded = state;
            ts += 1;
        }
    }
    out
}

/// The return of one episode of `ctl` from `start` towards `goal` for the maze's full length,
/// and the first step after which the ball lay within the goal's disc (None: never).
pub fn run_episode(maze: &Maze, ctl: &mut WaypointController, start: State, goal: [f64; 2], rng: &mut ChaCha8Rng) -> (f64, Option<usize>) {
    maze.rollout(start, goal, |_, s| ctl.action(maze, s, goal, rng).0, |_| {})
}

/// D4RL's reference-score protocol (`maze2d_controller.py`, how ref_max was measured): `n`
/// episodes of the fixed goal with **one** controller for all of them. Its target never changes
/// after the first episode, so it never replans: from the second episode on it heads straight
/// for the goal from wherever the reset put the ball (its waypoint index is past the last
/// waypoint) and can stay pressed against a wall. ref_max is therefore well below what a
/// replanning expert scores.
pub fn reference_returns(maze: &Maze, n: usize, rng: &mut ChaCha8Rng) -> Vec<f64> {
    let mut ctl = WaypointController::default();
    (0..n)
        .map(|_| {
            let start = maze.reset(rng);
            run_episode(maze, &mut ctl, start, maze.goal_point(), rng).0
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::super::maze::MazeKind;
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn grid_paths_are_shortest_and_prefer_the_documented_tie_order() {
        let m = Maze::new(MazeKind::Umaze);
        // (3, 1) → (1, 1): the U, 6 moves.
        let p = grid_path(&m, (3, 1), (1, 1));
        assert_eq!(p, vec![(3, 2), (3, 3), (2, 3), (1, 3), (1, 2), (1, 1)]);
        let l = Maze::new(MazeKind::Large);
        let far = grid_path(&l, (1, 1), (7, 9));
        assert_eq!(far.last(), Some(&(7, 9)));
        for w in far.windows(2) {
            assert_eq!((w[0].0 - w[1].0).abs() + (w[0].1 - w[1].1).abs(), 1, "one cell per move");
        }
    }

    #[test]
    fn maze_moves_are_the_documented_distances_and_episodes_say_when_the_goal_was_reached() {
        // The reference's longest BFS distance to the goal: 6 / 10 / 18 moves.
        for (k, longest) in [(MazeKind::Umaze, 6), (MazeKind::Medium, 10), (MazeKind::Large, 18)] {
            let m = Maze::new(k);
            let g = m.goal_point();
            let far = m.free.iter().map(|&(i, j)| maze_moves(&m, [i as f64 + 0.09, j as f64 - 0.09], g)).max();
            assert_eq!(far, Some(longest), "{k:?}");
            assert_eq!(maze_moves(&m, [g[0] + 0.1, g[1]], g), 0, "{k:?}: the goal's own cell");
        }
        // The replanning expert on U-Maze: it arrives, and once there it stays (the return
        // counts every step from its arrival on).
        let m = Maze::new(MazeKind::Umaze);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for _ in 0..10 {
            let start = m.reset(&mut rng);
            let (ret, first) = run_episode(&m, &mut WaypointController::default(), start, m.goal_point(), &mut rng);
            let first = first.expect("the expert reaches U-Maze's goal");
            assert!(
                first >= 1 && (ret - (m.kind.episode_steps() - first + 1) as f64).abs() < 0.5,
                "arrived after {first} steps, return {ret}"
            );
        }
    }

    #[test]
    fn the_expert_reaches_the_goal_from_every_free_cell_of_every_maze() {
        for k in MazeKind::ALL {
            let m = Maze::new(k);
            let mut rng = ChaCha8Rng::seed_from_u64(2);
            for &(i, j) in &m.free {
                for g in [m.goal_point(), m.random_target(&mut rng)] {
                    let mut s = State { pos: [i as f64, j as f64], vel: [0.0, 0.0] };
                    let mut ctl = WaypointController::default();
                    let mut arrived = false;
                    for _ in 0..2000 {
                        let (a, done) = ctl.action(&m, &s, g, &mut rng);
                        if done {
                            arrived = true;
                            break;
                        }
                        m.step(&mut s, a);
                    }
                    assert!(arrived, "{k:?}: from ({i}, {j}) the expert never reached {g:?} (stuck at {:?})", s.pos);
                }
            }
        }
    }

    #[test]
    fn the_stream_is_reproducible_and_redraws_goals() {
        let m = Maze::new(MazeKind::Medium);
        let a = generate(&m, 5000, &mut ChaCha8Rng::seed_from_u64(7));
        let b = generate(&m, 5000, &mut ChaCha8Rng::seed_from_u64(7));
        assert_eq!(a.obs, b.obs);
        let goals: std::collections::BTreeSet<(i64, i64)> = a.goal.iter().map(|&g| gridify(g)).collect();
        assert!(goals.len() >= 3, "goals are re-drawn on arrival: {goals:?}");
        assert!(a.act.iter().all(|u| u[0].abs() <= 1.0 && u[1].abs() <= 1.0));
    }
}
