//! The expert stream as parquet, Diffuser's segmentation into paths (reference A5), windows of
//! H steps of [action(2) | observation(4)] and the per-dimension limits normaliser.

use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result};
use arrow_array::{ArrayRef, Float64Array, Int32Array, Int64Array, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema};
use serde::{Deserialize, Serialize};

use super::expert::Stream;
use super::maze::{Maze, MazeKind, GOAL_RADIUS};
use crate::engine::parquet::{column, read_batches};

/// Features per plan step: [ux, uy, x, y, vx, vy] (Diffuser: actions first).
pub const TRANSITION: usize = 6;

/// Diffuser's `maze2d_set_terminals` against the fixed goal: a path ends at t when the ball is
/// within 0.5 of G at t and not at t + 1. Returns each stream row's path id.
pub fn segment(maze: &Maze, s: &Stream) -> Vec<i32> {
    let g = maze.goal_point();
    let at = |o: &[f64; 4]| ((o[0] - g[0]).powi(2) + (o[1] - g[1]).powi(2)).sqrt() <= GOAL_RADIUS;
    let mut id = 0;
    let mut out = Vec::with_capacity(s.obs.len());
    for t in 0..s.obs.len() {
        out.push(id);
        if t + 1 < s.obs.len() && at(&s.obs[t]) && !at(&s.obs[t + 1]) {
            id += 1;
        }
    }
    out
}

/// The stream row `t` as a plan step.
pub fn step_of(s: &Stream, t: usize) -> [f64; TRANSITION] {
    let (a, o) = (s.act[t], s.obs[t]);
    [a[0], a[1], o[0], o[1], o[2], o[3]]
}

/// Diffuser's `LimitsNormalizer`: each dimension's [min, max] over the data maps to [−1, 1].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Limits {
    pub min: [f64; TRANSITION],
    pub max: [f64; TRANSITION],
}

impl Limits {
    /// Over the stream's steps and the goals it pursues (trip windows end at rest on them, and
    /// a goal's noise can put it beyond every position the ball visited).
    pub fn fit(s: &Stream) -> Self {
        let mut l = Limits { min: [f64::INFINITY; TRANSITION], max: [f64::NEG_INFINITY; TRANSITION] };
        for t in 0..s.obs.len() {
            let g = s.goal[t];
            for (d, v) in step_of(s, t).into_iter().chain([g[0], g[1]]).enumerate() {
                let d = if d < TRANSITION { d } else { d - 4 };
                l.min[d] = l.min[d].min(v);
                l.max[d] = l.max[d].max(v);
            }
        }
        l
    }
    pub fn normalise(&self, d: usize, v: f64) -> f64 {
        2.0 * (v - self.min[d]) / (self.max[d] - self.min[d]).max(1e-9) - 1.0
    }
    /// As Diffuser's: clipped to [−1, 1] first.
    pub fn denormalise(&self, d: usize, y: f64) -> f64 {
        (y.clamp(-1.0, 1.0) + 1.0) / 2.0 * (self.max[d] - self.min[d]) + self.min[d]
    }
}

/// The stream rows of the train split: the validation split is the stream's last paths (split
/// by path, never inside one), `val_share` of them but never all.
pub fn train_rows(paths: &[i32], val_share: f64) -> usize {
    let n_paths = paths.last().map_or(0, |&p| p + 1);
    let first_val = n_paths - ((n_paths as f64 * val_share).ceil() as i32).min(n_paths - 1).max(0);
    paths.iter().take_while(|&&p| p < first_val).count()
}

/// A window: `rows` stream rows from `start`, all inside one path or trip; when `rows` is
/// short of the horizon, the plan's remaining steps hold the ball at rest on the goal the last
/// of them pursued ([`PlanWindows::Trips`]); more rows than the horizon are resampled to it
/// ([`PlanWindows::TripsStretched`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlanWindow {
    pub path: i32,
    pub start: usize,
    pub rows: usize,
}

/// How the stream is cut into training windows (serde names in the config).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlanWindows {
    /// Diffuser's (A5): every H-step stretch inside one of its paths, no padding. A window's end
    /// is wherever the ball is after H steps: moving (0.17 % of Large's windows end slower than
    /// 0.3 cells/s), and where it lies a few moves from the start the stretch is a detour.
    Paths,
    /// The expert's trips (the rows that pursue one goal, up to the arrival): a window from
    /// every row of a trip, its steps past the arrival the ball at rest on that goal, as an
    /// episode's plan must end (A5 pins [goal, 0, 0]): the way there, then staying.
    Trips,
    /// As `trips`, but where the rest of a trip is longer than H the window takes all of it,
    /// resampled to H steps (velocities scaled to the faster clock), and ends at rest on the goal:
    /// every window joins its start to its goal, also where the expert's pace would take longer.
    #[default]
    TripsStretched,
}

impl PlanWindows {
    /// Its serde name: the folder of its windows where a maze cuts more than one kind.
    pub fn name(self) -> &'static str {
        match self {
            PlanWindows::Paths => "paths",
            PlanWindows::Trips => "trips",
            PlanWindows::TripsStretched => "trips_stretched",
        }
    }

    /// For the report.
    pub fn describe(self) -> &'static str {
        match self {
            PlanWindows::Paths => "H-step stretches inside Diffuser's paths, no padding (A5)",
            PlanWindows::Trips => "from every step of an expert trip towards one goal, the steps after its arrival the ball at rest on that goal ([0, 0, goal, 0, 0]; ARCHITECTURE.md, \"Planning\")",
            PlanWindows::TripsStretched => "from every step of an expert trip towards one goal to its arrival, resampled to H steps where longer, then the ball at rest on that goal ([0, 0, goal, 0, 0]; ARCHITECTURE.md, \"Planning\")",
        }
    }
}

/// Every window start that stays inside its path (Diffuser's `use_padding = False`; the last
/// step of each path is dropped as `process_maze2d_episode` does), then `max_windows` of them
/// evenly spaced (0 = all).
pub fn windows(paths: &[i32], horizon: usize, max_windows: usize) -> Vec<PlanWindow> {
    let mut all = Vec::new();
    let mut a = 0;
    while a < paths.len() {
        let mut b = a;
        while b < paths.len() && paths[b] == paths[a] {
            b += 1;
        }
        let len = (b - a).saturating_sub(1);
        for start in 0..len.saturating_sub(horizon) {
            all.push(PlanWindow { path: paths[a], start: a + start, rows: horizon });
        }
        a = b;
    }
    crate::engine::metrics::subset(&all, max_windows)
}

/// The expert's trips inside rows `lo..hi` that end by arriving, as (first row, rows): a trip
/// ends where the pursued goal changes. One that ends by the expert's time-out (the ball is then
/// elsewhere) or runs past `lo..hi` is left out.
pub fn trips(s: &Stream, lo: usize, hi: usize) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut a = lo;
    while a < hi {
        let mut b = a + 1;
        while b < s.goal.len() && s.goal[b] == s.goal[a] {
            b += 1;
        }
        let last = s.obs[b - 1];
        let started = a == 0 || s.goal[a - 1] != s.goal[a];
        if started && b <= hi && b < s.goal.len() && super::expert::reached([last[0], last[1]], s.goal[a]) {
            out.push((a, b - a));
        }
        a = b;
    }
    out
}

/// A window from every row of every arriving trip in rows `lo..hi` (`paths` names the path of
/// its first row), then `max_windows` of them evenly spaced (0 = all). `stretch`: a window takes
/// the whole rest of its trip, more than `horizon` rows where it is longer ([`window_steps`]).
pub fn trip_windows(s: &Stream, paths: &[i32], lo: usize, hi: usize, horizon: usize, max_windows: usize, stretch: bool) -> Vec<PlanWindow> {
    let mut all = Vec::new();
    for (a, len) in trips(s, lo, hi) {
        for start in a..a + len {
            let rest = a + len - start;
            all.push(PlanWindow { path: paths[start], start, rows: if stretch { rest } else { rest.min(horizon) } });
        }
    }
    crate::engine::metrics::subset(&all, max_windows)
}

/// The windows that `kind` cuts from rows `lo..hi` of the stream (`max_windows` of them evenly
/// spaced, 0 = all): the train split is `0..train_rows`, the validation split the rest. One
/// function for the window stage and the retrieval baseline, so both see the same windows.
pub fn windows_in(
    kind: PlanWindows,
    s: &Stream,
    paths: &[i32],
    lo: usize,
    hi: usize,
    horizon: usize,
    max_windows: usize,
) -> Vec<PlanWindow> {
    match kind {
        PlanWindows::Paths => {
            windows(&paths[lo..hi], horizon, max_windows).into_iter().map(|w| PlanWindow { start: w.start + lo, ..w }).collect()
        }
        PlanWindows::Trips | PlanWindows::TripsStretched => {
            trip_windows(s, paths, lo, hi, horizon, max_windows, kind == PlanWindows::TripsStretched)
        }
    }
}

/// The position of a window's last plan step, as [`window_steps`] gives it, without building them.
pub fn window_end(s: &Stream, w: &PlanWindow, horizon: usize) -> [f64; 2] {
    if w.rows == horizon {
        let o = s.obs[w.start + horizon - 1];
        [o[0], o[1]]
    } else {
        s.goal[w.start + w.rows - 1]
    }
}

/// A window's plan steps: its stream rows, then the ball at rest on the goal of the last one.
/// More rows than steps (stretched trips): the rows and the rest after them resampled to the
/// horizon, the nearest row for each step, its velocity scaled to the faster clock.
pub fn window_steps(s: &Stream, w: &PlanWindow, horizon: usize) -> Vec<[f64; TRANSITION]> {
    let last = w.start + w.rows - 1;
    let g = s.goal[last];
    let rest = [0.0, 0.0, g[0], g[1], 0.0, 0.0];
    if w.rows <= horizon {
        return (0..horizon).map(|k| if k < w.rows { step_of(s, w.start + k) } else { rest }).collect();
    }
    let speedup = w.rows as f64 / (horizon - 1) as f64;
    (0..horizon)
        .map(|k| {
            let j = (k as f64 * speedup).round() as usize;
            if j >= w.rows {
                return rest;
            }
            let mut st = step_of(s, w.start + j);
            st[4] *= speedup;
            st[5] *= speedup;
            st
        })
        .collect()
}

/// What the network sees beside Diffuser's [action | observation] (serde names in the config).
/// The extra channels are known, so they are pinned at every step and the loss skips them:
/// the network stays unconditional and the pin stays the only way in.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlanContext {
    /// A5 as written: 6 channels, start and goal only at steps 0 and H − 1. At t = 0 of the
    /// flow (pure noise) a translation-invariant network cannot tell a pinned entry from the
    /// noise beside it except through the zero padding at the window's edges: it learns to use
    /// the pins very slowly (Diffuser trains 2 × 10⁶ steps; ours ignored them, measured).
    #[serde(alias = "none")]
    Diffuser,
    /// + the plan clock τ = 2k/(H − 1) − 1 and the start and goal positions at every step
    /// (11 channels): every step knows where in the plan it is and where the plan must go,
    /// whatever the receptive field.
    #[default]
    ClockAndEnds,
}

impl PlanContext {
    /// For the report.
    pub fn describe(self) -> &'static str {
        match self {
            PlanContext::Diffuser => "[action | observation] only (Diffuser's six channels)",
            PlanContext::ClockAndEnds => "[action | observation | plan clock | start x, y | goal x, y], the last five pinned at every step (ARCHITECTURE.md, \"Planning\")",
        }
    }

    /// Channels per plan step (the U-Net's transition dim).
    pub fn channels(self) -> usize {
        match self {
            PlanContext::Diffuser => TRANSITION,
            PlanContext::ClockAndEnds => TRANSITION + 5,
        }
    }
}

/// Which observation entries the plan's ends pin, in training (the window's own) and in planning
/// (the start observation and the goal) alike (serde names in the config).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlanPins {
    /// A5 as written: the whole start observation and [goal, 0, 0]. A goal at rest is in the
    /// data's tail: 0.17 % of Large's train windows end slower than 0.3 cells/s.
    #[default]
    Observations,
    /// The start observation and the goal's position; the plan's end velocity is the network's.
    GoalPosition,
    /// Both ends' positions only.
    Positions,
}

impl PlanPins {
    /// Whether observation entry `d` (0..4: x, y, vx, vy) is pinned at the first or last step.
    pub fn pins(self, last: bool, d: usize) -> bool {
        match self {
            PlanPins::Observations => true,
            PlanPins::GoalPosition => !last || d < 2,
            PlanPins::Positions => d < 2,
        }
    }

    /// For the report.
    pub fn describe(self) -> &'static str {
        match self {
            PlanPins::Observations => "the start observation at step 0 and [goal, 0, 0] at step H − 1 (A5)",
            PlanPins::GoalPosition => {
                "the start observation at step 0 and the goal's position at step H − 1 (its velocity left to the network)"
            }
            PlanPins::Positions => "the start's and the goal's positions only",
        }
    }
}

/// One plan's channels, normalised: `steps` [action | observation] rows (the observation rows
/// are only read at the ends when sampling: pass zeros elsewhere), the start observation and
/// goal position, extended by `ctx`'s context.
pub fn plan_rows(lim: &Limits, ctx: PlanContext, steps: &[[f64; TRANSITION]], start: [f64; 2], goal: [f64; 2], out: &mut Vec<f32>) {
    let h = steps.len();
    for (k, row) in steps.iter().enumerate() {
        out.extend(row.iter().enumerate().map(|(d, &v)| lim.normalise(d, v) as f32));
        if ctx == PlanContext::ClockAndEnds {
            out.push(crate::engine::models::train::clock_value(k, h));
            out.extend([start[0], start[1], goal[0], goal[1]].iter().enumerate().map(|(d, &v)| lim.normalise(2 + d % 2, v) as f32));
        }
    }
}

/// Windows as the shared trainer's arrays: no tokens, no global vector; the observation part of
/// the first and last step pinned (Diffuser's conditions {0: start, H−1: end}), and `ctx`'s
/// context channels at every step.
pub fn window_set(
    s: &Stream,
    lim: &Limits,
    w: &[PlanWindow],
    horizon: usize,
    ctx: PlanContext,
    pins: PlanPins,
) -> crate::engine::models::train::WindowSet {
    let f = ctx.channels();
    let mut ws = crate::engine::models::train::WindowSet {
        n: w.len(),
        t: 0,
        h: horizon,
        hf: 0,
        f,
        g: 0,
        pin_mask: Some(pin_mask(horizon, ctx, pins)),
        ..Default::default()
    };
    ws.future.reserve(w.len() * horizon * f);
    for win in w {
        let steps = window_steps(s, win, horizon);
        let (a, b) = (steps[0], steps[horizon - 1]);
        plan_rows(lim, ctx, &steps, [a[2], a[3]], [b[2], b[3]], &mut ws.future);
    }
    ws
}

/// (H·F) 1 at the observation entries `pins` names at steps 0 and H − 1 and at every context entry.
pub fn pin_mask(horizon: usize, ctx: PlanContext, pins: PlanPins) -> Vec<f32> {
    let f = ctx.channels();
    let mut m = vec![0.0; horizon * f];
    for t in 0..horizon {
        let ends = t == 0 || t == horizon - 1;
        for d in 2..f {
            if (ends && d < TRANSITION && pins.pins(t == horizon - 1, d - 2)) || d >= TRANSITION {
                m[t * f + d] = 1.0;
            }
        }
    }
    m
}

fn stream_schema() -> Arc<Schema> {
    let f = |n: &str| Field::new(n, DataType::Float64, false);
    Arc::new(Schema::new(vec![
        Field::new("maze", DataType::Utf8, false),
        Field::new("step", DataType::Int64, false),
        Field::new("path", DataType::Int32, false),
        f("x"),
        f("y"),
        f("vx"),
        f("vy"),
        f("ux"),
        f("uy"),
        f("goal_x"),
        f("goal_y"),
    ]))
}

/// The stream with its path ids (one row per control step of 0.01 s).
pub fn stream_batch(maze: MazeKind, s: &Stream, paths: &[i32]) -> Result<RecordBatch> {
    let n = s.obs.len();
    let f = |g: &dyn Fn(usize) -> f64| -> ArrayRef { Arc::new(Float64Array::from_iter_values((0..n).map(g))) };
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values((0..n).map(|_| maze.name()))),
        Arc::new(Int64Array::from_iter_values(0..n as i64)),
        Arc::new(Int32Array::from_iter_values(paths.iter().copied())),
        f(&|t| s.obs[t][0]),
        f(&|t| s.obs[t][1]),
        f(&|t| s.obs[t][2]),
        f(&|t| s.obs[t][3]),
        f(&|t| s.act[t][0]),
        f(&|t| s.act[t][1]),
        f(&|t| s.goal[t][0]),
        f(&|t| s.goal[t][1]),
    ];
    Ok(RecordBatch::try_new(stream_schema(), cols)?)
}

pub fn read_stream(path: &Path) -> Result<(Stream, Vec<i32>)> {
    let (mut s, mut paths) = (Stream::default(), Vec::new());
    for b in read_batches(path)? {
        let b = b?;
        let at = || format!("{}", path.display());
        let c: Vec<&Float64Array> = ["x", "y", "vx", "vy", "ux", "uy", "goal_x", "goal_y"]
            .iter()
            .map(|n| column::<Float64Array>(&b, n).with_context(at))
            .collect::<Result<_>>()?;
        let p = column::<Int32Array>(&b, "path").with_context(at)?;
        for i in 0..b.num_rows() {
            s.obs.push([c[0].value(i), c[1].value(i), c[2].value(i), c[3].value(i)]);
            s.act.push([c[4].value(i), c[5].value(i)]);
            s.goal.push([c[6].value(i), c[7].value(i)]);
            paths.push(p.value(i));
        }
    }
    Ok((s, paths))
}

fn windows_schema() -> Arc<Schema> {
    Arc::new(Schema::new(vec![
        Field::new("maze", DataType::Utf8, false),
        Field::new("split", DataType::Utf8, false),
        Field::new("path", DataType::Int32, false),
        Field::new("start_step", DataType::Int64, false),
        Field::new("stream_rows", DataType::Int32, false),
        Field::new("horizon", DataType::Int32, false),
    ]))
}

/// Windows as an index into the stream (rows `start_step` .. `start_step + stream_rows`; the
/// plan's other `horizon − stream_rows` steps hold the ball at rest on the last row's goal).
pub fn windows_batch(maze: MazeKind, split: &str, w: &[PlanWindow], horizon: usize) -> Result<RecordBatch> {
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(w.iter().map(|_| maze.name()))),
        Arc::new(StringArray::from_iter_values(w.iter().map(|_| split))),
        Arc::new(Int32Array::from_iter_values(w.iter().map(|x| x.path))),
        Arc::new(Int64Array::from_iter_values(w.iter().map(|x| x.start as i64))),
        Arc::new(Int32Array::from_iter_values(w.iter().map(|x| x.rows as i32))),
        Arc::new(Int32Array::from_iter_values(w.iter().map(|_| horizon as i32))),
    ];
    Ok(RecordBatch::try_new(windows_schema(), cols)?)
}

pub fn read_windows(path: &Path) -> Result<Vec<PlanWindow>> {
    let mut out = Vec::new();
    for b in read_batches(path)? {
        let b = b?;
        let at = || format!("{}", path.display());
        let (p, s) = (column::<Int32Array>(&b, "path").with_context(at)?, column::<Int64Array>(&b, "start_step").with_context(at)?);
        let (r, h) = (column::<Int32Array>(&b, "stream_rows").with_context(at)?, column::<Int32Array>(&b, "horizon").with_context(at)?);
        for i in 0..b.num_rows() {
            anyhow::ensure!(
                r.value(i) >= 1 && h.value(i) >= 2,
                "{}: row {i}: stream_rows {} (at least 1) or horizon {} (at least 2)",
                path.display(),
                r.value(i),
                h.value(i)
            );
            out.push(PlanWindow { path: p.value(i), start: s.value(i) as usize, rows: r.value(i) as usize });
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::super::expert::generate;
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn paths_end_when_the_ball_leaves_the_goal_and_windows_stay_inside_them() {
        let m = Maze::new(MazeKind::Umaze);
        let s = generate(&m, 20_000, &mut rand_chacha::ChaCha8Rng::seed_from_u64(1));
        let paths = segment(&m, &s);
        assert!(paths.last().copied().unwrap_or(0) >= 2, "the umaze stream passes its goal often");
        let g = m.goal_point();
        let at = |t: usize| ((s.obs[t][0] - g[0]).powi(2) + (s.obs[t][1] - g[1]).powi(2)).sqrt() <= GOAL_RADIUS;
        for t in 1..paths.len() {
            if paths[t] != paths[t - 1] {
                assert!(at(t - 1) && !at(t), "a new path starts at {t} only as the ball leaves the goal");
            }
        }
        let w = windows(&paths, 64, 0);
        assert!(!w.is_empty());
        for x in &w {
            assert!(paths[x.start..x.start + 65].iter().all(|&p| p == x.path), "a window and the step after it lie in one path");
        }
        let lim = Limits::fit(&s);
        let ws = window_set(&s, &lim, &w[..10], 64, PlanContext::Diffuser, PlanPins::Observations);
        assert!(ws.future.iter().all(|v| (-1.0..=1.0).contains(v)));
        assert!((lim.denormalise(2, lim.normalise(2, 2.5)) - 2.5).abs() < 1e-9);
        assert_eq!(ws.pin_mask.as_ref().unwrap().iter().sum::<f32>(), 8.0, "4 observation entries at 2 steps");
        // The context: the same six channels first, then the clock and both ends, pinned throughout.
        let wc = window_set(&s, &lim, &w[..10], 64, PlanContext::ClockAndEnds, PlanPins::Observations);
        assert_eq!((wc.f, wc.future.len()), (11, 10 * 64 * 11));
        assert_eq!(wc.pin_mask.as_ref().unwrap().iter().sum::<f32>(), 8.0 + 5.0 * 64.0);
        // Fewer end pins leave exactly those velocity entries to the network.
        for (pins, free) in
            [(PlanPins::GoalPosition, vec![(63, 4), (63, 5)]), (PlanPins::Positions, vec![(0, 4), (0, 5), (63, 4), (63, 5)])]
        {
            let m = pin_mask(64, PlanContext::ClockAndEnds, pins);
            let full = wc.pin_mask.as_ref().unwrap();
            let differ: Vec<(usize, usize)> = (0..m.len()).filter(|&i| m[i] != full[i]).map(|i| (i / 11, i % 11)).collect();
            assert_eq!(differ, free, "{pins:?}");
        }
        for (i, x) in w[..10].iter().enumerate() {
            let row = |k: usize| &wc.future[(i * 64 + k) * 11..(i * 64 + k + 1) * 11];
            for k in [0, 17, 63] {
                assert_eq!(&row(k)[..6], &ws.future[(i * 64 + k) * 6..(i * 64 + k + 1) * 6]);
                assert!((row(k)[6] - (2.0 * k as f32 / 63.0 - 1.0)).abs() < 1e-6, "the clock runs from -1 to 1");
                let (a, b) = (s.obs[x.start], s.obs[x.start + 63]);
                for (d, v) in [a[0], a[1], b[0], b[1]].into_iter().enumerate() {
                    assert!((lim.denormalise(2 + d % 2, row(k)[7 + d] as f64) - v).abs() < 1e-5, "start and end at every step");
                }
            }
        }
    }

    #[test]
    fn trip_windows_follow_one_goal_to_its_arrival_and_then_rest_there() {
        let m = Maze::new(MazeKind::Umaze);
        let s = generate(&m, 20_000, &mut rand_chacha::ChaCha8Rng::seed_from_u64(3));
        let paths = segment(&m, &s);
        let (lo, hi, h) = (1000, 15_000, 128);
        let trips = trips(&s, lo, hi);
        assert!(trips.len() >= 20, "{} trips", trips.len());
        for &(a, len) in &trips {
            assert!(a >= lo && a + len <= hi && s.goal[a - 1] != s.goal[a] && s.goal[a + len] != s.goal[a], "a whole trip inside the rows");
            assert!(s.goal[a..a + len].iter().all(|g| *g == s.goal[a]), "one goal");
            let last = s.obs[a + len - 1];
            let gc = [s.goal[a][0].round(), s.goal[a][1].round()];
            assert!((last[0] - gc[0]).hypot(last[1] - gc[1]) < 0.1 + 1e-9, "it ends at its goal's cell centre");
        }
        // Every arrival inside the rows (a goal change while the ball is at its goal) ends a trip.
        let arrivals = (lo + 1..hi - 1)
            .filter(|&t| s.goal[t] != s.goal[t + 1] && super::super::expert::reached([s.obs[t][0], s.obs[t][1]], s.goal[t]))
            .count();
        assert!(arrivals - trips.len() <= 1, "{arrivals} arrivals, {} trips (the first may start before the rows)", trips.len());
        let w = trip_windows(&s, &paths, lo, hi, h, 0, false);
        assert_eq!(w.len(), trips.iter().map(|t| t.1).sum::<usize>(), "a window from every row of every trip");
        assert!(w.iter().any(|x| x.rows == h) && w.iter().any(|x| x.rows == 1));
        let lim = Limits::fit(&s);
        let sub: Vec<PlanWindow> = w.iter().copied().step_by(97).collect();
        let ws = window_set(&s, &lim, &sub, h, PlanContext::ClockAndEnds, PlanPins::Observations);
        for (i, x) in sub.iter().enumerate() {
            let steps = window_steps(&s, x, h);
            let g = s.goal[x.start + x.rows - 1];
            for (k, st) in steps.iter().enumerate() {
                if k < x.rows {
                    assert_eq!(*st, step_of(&s, x.start + k));
                    assert_eq!(s.goal[x.start + k], g, "the stream rows pursue one goal");
                } else {
                    assert_eq!(*st, [0.0, 0.0, g[0], g[1], 0.0, 0.0], "at rest on the goal, no action");
                }
            }
            // A padded window's pinned end is A5's planning pin: [goal, 0, 0].
            let end = &ws.future[(i * h + h - 1) * 11..(i * h + h) * 11];
            if x.rows < h {
                for (d, v) in [g[0], g[1], 0.0, 0.0].into_iter().enumerate() {
                    assert!((lim.denormalise(2 + d, end[2 + d] as f64) - v).abs() < 1e-5);
                    assert!((lim.denormalise(2 + d % 2, end[9 + d % 2] as f64) - [g[0], g[1]][d % 2]).abs() < 1e-5, "the goal channels");
                }
            }
        }
        // Stretched: every window runs to its trip's arrival and ends at rest; a longer rest of
        // the trip is resampled to the horizon, its velocities scaled to the faster clock.
        let st = trip_windows(&s, &paths, lo, hi, 32, 0, true);
        assert_eq!(st.len(), w.len());
        assert!(st.iter().all(|x| x.rows >= 1 && s.goal[x.start + x.rows] != s.goal[x.start]), "each window ends at its trip's arrival");
        let long: Vec<&PlanWindow> = st.iter().filter(|x| x.rows > 32).collect();
        assert!(long.len() > 100);
        for x in long.iter().step_by(37) {
            let steps = window_steps(&s, x, 32);
            let g = s.goal[x.start];
            assert_eq!(steps[31], [0.0, 0.0, g[0], g[1], 0.0, 0.0]);
            let f = x.rows as f64 / 31.0;
            for k in [0, 15, 30] {
                let j = (k as f64 * f).round() as usize;
                let o = s.obs[x.start + j];
                assert_eq!(steps[k][2..4], o[..2], "step {k} is row {j} of the trip");
                assert!((steps[k][4] - o[2] * f).abs() < 1e-12 && (steps[k][5] - o[3] * f).abs() < 1e-12);
            }
        }
        // The rows before `lo` hold the first trip's start: no window starts mid-trip.
        assert!(trip_windows(&s, &paths, trips[0].0 + 1, hi, h, 0, false).iter().all(|x| x.start >= trips[1].0));
    }

    #[test]
    fn stream_and_windows_round_trip_through_parquet() {
        let m = Maze::new(MazeKind::Medium);
        let s = generate(&m, 3000, &mut rand_chacha::ChaCha8Rng::seed_from_u64(2));
        let paths = segment(&m, &s);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("s.parquet");
        crate::engine::parquet::write_parquet_atomic(&p, &stream_batch(MazeKind::Medium, &s, &paths).unwrap()).unwrap();
        let (back, bp) = read_stream(&p).unwrap();
        assert_eq!(back.obs, s.obs);
        assert_eq!(back.act, s.act);
        assert_eq!(bp, paths);
        let mut w = windows(&paths, 32, 50);
        w.extend(trip_windows(&s, &paths, 0, paths.len(), 32, 50, true));
        assert!(w.iter().any(|x| x.rows < 32));
        let q = dir.path().join("w.parquet");
        crate::engine::parquet::write_parquet_atomic(&q, &windows_batch(MazeKind::Medium, "train", &w, 32).unwrap()).unwrap();
        assert_eq!(read_windows(&q).unwrap(), w);
    }
}
