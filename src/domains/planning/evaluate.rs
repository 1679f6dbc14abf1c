//! Evaluate: Diffuser's protocol (reference A5) for every model. Each episode resets the ball
//! (a fresh seed, never in the data), picks the goal (fixed `G`, or a random one for Multi2D),
//! plans once with the start observation and [goal, 0, 0] pinned at the plan's first and last
//! step, then follows the plan for the whole episode with action = (plan position − position) +
//! (plan velocity − velocity). Rows: normalised score (mean and standard error over episodes)
//! per maze, task, model and sampling steps, and time per plan. Beside that open loop, our two
//! planners also run closed loop at one step (`closed_loop`: planned again every
//! `evaluate.replan_every` control steps from the reached state).

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use anyhow::Result;
use arrow_array::{ArrayRef, Float64Array, Int64Array, RecordBatch, StringArray, UInt64Array};
use arrow_schema::{DataType, Field, Schema};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::ablation;
use super::dataset::{self, TRANSITION};
use super::maze::{EpisodeRun, Maze, MazeKind, State};
use super::{expert, mean_se, ModelCard, PlanningConfig, Task};
use crate::engine::metrics::{KeyColumn, MetricRow};
use crate::engine::models::cfm::Pin;
use crate::engine::models::noise::tensor3;
use crate::engine::models::unet::Cond;
use crate::engine::models::{Generative, TrainedUnet};
use crate::engine::stage::StageSummary;

/// A trained planning U-Net (fused CPU path on flex).
pub struct Planner {
    pub model: Generative,
    /// Its rows' model name: the family's (`tcfm`, `ddpm`), or a published planner's or an
    /// ablation variant's (`tcfm_ref`, `diffuser_ref+trip_windows`, …).
    pub name: String,
    pub card: ModelCard,
    unet: TrainedUnet,
}

impl Planner {
    /// The main `model` of a maze, trained under `train_dir`.
    pub fn load(cfg: &PlanningConfig, train_dir: &Path, maze: MazeKind, model: Generative) -> Result<Self> {
        Self::load_set(cfg, &train_dir.join(maze.name()), model, model.name().into())
    }

    /// The `model` family of the set trained into `set_dir` (a maze's folder, or a variant's).
    fn load_set(cfg: &PlanningConfig, set_dir: &Path, model: Generative, name: String) -> Result<Self> {
        let (card, unet) = crate::engine::models::card::load(&set_dir.join(model.name()), cfg.models.device, cfg.models.eval_batch)?;
        Ok(Self { model, name, card, unet })
    }

    /// The most sampling steps this model takes (DDPM: its T; T-CFM: the same, for the comparison).
    pub fn max_steps(&self) -> usize {
        self.card.ddpm_timesteps
    }

    /// One plan per (start observation, goal), in the environment's units: H × [ux, uy, x, y, vx, vy].
    pub fn plan(&self, starts: &[[f64; 4]], goals: &[[f64; 2]], steps: usize, seed: u64) -> Result<Vec<Vec<[f64; TRANSITION]>>> {
        let device = &self.unet.device;
        let (h, lim, ctx, pins) = (self.card.horizon, &self.card.domain.limits, self.card.domain.context, self.card.domain.pins);
        let f = ctx.channels();
        let mask = tensor3(dataset::pin_mask(h, ctx, pins), [1, h, f], device);
        let mut out = Vec::with_capacity(starts.len());
        for (c, (sc, gc)) in starts.chunks(self.unet.batch).zip(goals.chunks(self.unet.batch)).enumerate() {
            let b = sc.len();
            let values = pin_values(lim, ctx, pins, h, sc, gc);
            let pin = Pin { mask: mask.clone(), values: tensor3(values, [b, h, f], device) };
            let v = self.unet.sample(&Cond::default(), b, h, 1, steps, seed, c, Some(&pin))?;
            for i in 0..b {
                out.push((0..h).map(|t| std::array::from_fn(|d| lim.denormalise(d, v[(i * h + t) * f + d] as f64))).collect());
            }
        }
        Ok(out)
    }
}

/// The retrieval baseline: no network, a plan is looked up in the expert's data. It is the mean
/// of the `k` train windows (cut as `data.windows` cuts them for training, every one, not only
/// the training subset) whose first and last plan positions lie nearest the pinned start and
/// goal, by the larger of the two distances, with its ends pinned as a planner's are. With k = 1
/// a plan is the expert's own way (never inside a wall); a larger k averages routes where they
/// part, as the conditional mean that a one-step planner learns does.
pub struct Retrieval {
    stream: expert::Stream,
    windows: Vec<dataset::PlanWindow>,
    // Looked up once: `nearest` scans every window per plan (Large: 3.8 M; computing each end in
    // the scan cost 48.5–49.5 ms per plan against 39.5–45.9 stored, 2026-12-20).
    ends: Vec<[f64; 2]>,
    horizon: usize,
    k: usize,
    pins: dataset::PlanPins,
}

impl Retrieval {
    pub fn new(stream: expert::Stream, windows: Vec<dataset::PlanWindow>, horizon: usize, k: usize, pins: dataset::PlanPins) -> Self {
        let ends = windows.iter().map(|w| dataset::window_end(&stream, w, horizon)).collect();
        Self { stream, windows, ends, horizon, k: k.max(1), pins }
    }

    /// The chosen windows (nearest first).
    pub fn nearest(&self, start: [f64; 2], goal: [f64; 2]) -> Vec<dataset::PlanWindow> {
        let dist = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).hypot(a[1] - b[1]);
        let mut best: Vec<(f64, usize)> = Vec::with_capacity(self.k + 1);
        for (i, (w, end)) in self.windows.iter().zip(&self.ends).enumerate() {
            let o = self.stream.obs[w.start];
            let d = dist([o[0], o[1]], start).max(dist(*end, goal));
            if best.len() < self.k || d < best[best.len() - 1].0 {
                let at = best.partition_point(|&(e, _)| e <= d);
                best.insert(at, (d, i));
                best.truncate(self.k);
            }
        }
        best.into_iter().map(|(_, i)| self.windows[i]).collect()
    }

    pub fn plan(&self, start: [f64; 4], goal: [f64; 2]) -> Vec<[f64; TRANSITION]> {
        let (h, chosen) = (self.horizon, self.nearest([start[0], start[1]], goal));
        let mut plan = vec![[0.0; TRANSITION]; h];
        for w in &chosen {
            for (step, x) in plan.iter_mut().zip(dataset::window_steps(&self.stream, w, h)) {
                for (a, b) in step.iter_mut().zip(x) {
                    *a += b / chosen.len() as f64;
                }
            }
        }
        pin_ends(&mut plan, &start, goal, self.pins);
        plan
    }
}

/// What every plan pins, in the environment's units: of the start observation at step 0 and of
/// [goal, 0, 0] at step H − 1, the entries `pins` names.
fn pin_ends(steps: &mut [[f64; TRANSITION]], start: &[f64; 4], goal: [f64; 2], pins: dataset::PlanPins) {
    let h = steps.len();
    for (last, k, v) in [(false, 0, *start), (true, h - 1, [goal[0], goal[1], 0.0, 0.0])] {
        for d in (0..4).filter(|&d| pins.pins(last, d)) {
            steps[k][2 + d] = v[d];
        }
    }
}

/// The pinned entries of plans from `starts` to `goals` (normalised, (B, H, F)): the ends as
/// [`pin_ends`] and the context at every step (the other entries are placeholders: the mask
/// leaves them to the network).
pub fn pin_values(
    lim: &dataset::Limits,
    ctx: dataset::PlanContext,
    pins: dataset::PlanPins,
    h: usize,
    starts: &[[f64; 4]],
    goals: &[[f64; 2]],
) -> Vec<f32> {
    let mut values = Vec::with_capacity(starts.len() * h * ctx.channels());
    for (s, g) in starts.iter().zip(goals) {
        let mut steps = vec![[0.0; TRANSITION]; h];
        pin_ends(&mut steps, s, *g, pins);
        dataset::plan_rows(lim, ctx, &steps, [s[0], s[1]], *g, &mut values);
    }
    values
}

/// An evaluation episode: the reset state and the goal (reward target).
#[derive(Debug, Clone, Copy)]
pub struct Episode {
    pub start: State,
    pub goal: [f64; 2],
}

/// `n` episodes of a task from `seed` (episode e draws from its own stream: adding episodes
/// leaves the first ones as they were).
pub fn episodes(maze: &Maze, task: Task, n: usize, seed: u64) -> Vec<Episode> {
    (0..n)
        .map(|e| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_mul(1_000_003).wrapping_add(e as u64));
            rng.set_stream(2);
            let start = maze.reset(&mut rng);
            let goal = match task {
                Task::Single => maze.goal_point(),
                Task::Multi => maze.random_target(&mut rng),
            };
            Episode { start, goal }
        })
        .collect()
}

/// Follows a plan for the maze's whole episode (A5 step 4): the return, the first step in the
/// goal's disc and the executed positions.
pub fn follow(maze: &Maze, plan: &[[f64; TRANSITION]], ep: &Episode) -> (f64, Option<usize>, Vec<[f64; 2]>) {
    let mut path = Vec::with_capacity(maze.kind.episode_steps() + 1);
    path.push(ep.start.pos);
    let (ret, first) = maze.rollout(ep.start, ep.goal, |t, s| track(plan, t, s), |s| path.push(s.pos));
    (ret, first, path)
}

/// The controller's action `u` steps into a plan: (waypoint position − position) + (waypoint
/// velocity − velocity) toward the plan's next step, and toward its last position at rest once
/// the plan has run out.
fn track(plan: &[[f64; TRANSITION]], u: usize, s: &State) -> [f64; 2] {
    let h = plan.len();
    let wp = if u + 1 < h { plan[u + 1] } else { [0.0, 0.0, plan[h - 1][2], plan[h - 1][3], 0.0, 0.0] };
    [0, 1].map(|k| (wp[2 + k] - s.pos[k]) + (wp[4 + k] - s.vel[k]))
}

/// Closed loop: every `every` control steps (0: never) each episode is planned again from the
/// state it has reached, all episodes in one call `plan(observations, goals, round)`, and the
/// controller follows the newest plan from its first step. Round 0 plans from the episodes'
/// starts, so with `every` = 0 this is [`follow`] of the first plans. `plans` holds those first
/// plans; the time per plan counts the planning calls only.
fn closed_loop(
    maze: &Maze,
    eps: &[Episode],
    every: usize,
    mut plan: impl FnMut(&[[f64; 4]], &[[f64; 2]], u64) -> Result<Vec<Vec<[f64; TRANSITION]>>>,
) -> Result<Scored> {
    let goals: Vec<[f64; 2]> = eps.iter().map(|e| e.goal).collect();
    let mut runs: Vec<EpisodeRun> = eps.iter().map(|e| EpisodeRun::new(e.start)).collect();
    let mut paths: Vec<Vec<[f64; 2]>> = eps.iter().map(|e| vec![e.start.pos]).collect();
    let (mut first_plans, mut current, mut since, mut calls) = (Vec::new(), Vec::new(), 0usize, 0usize);
    let mut planning = std::time::Duration::ZERO;
    for t in 0..maze.kind.episode_steps() {
        if t == 0 || (every > 0 && t % every == 0) {
            let obs: Vec<[f64; 4]> = runs.iter().map(|r| r.state.obs()).collect();
            let t0 = std::time::Instant::now();
            current = plan(&obs, &goals, calls as u64)?;
            planning += t0.elapsed();
            anyhow::ensure!(
                current.len() == eps.len() && current.iter().all(|p| !p.is_empty()),
                "a planner returned no plan for an episode"
            );
            if t == 0 {
                first_plans = current.clone();
            }
            (since, calls) = (t, calls + 1);
        }
        for ((r, pl), (e, path)) in runs.iter_mut().zip(&current).zip(eps.iter().zip(paths.iter_mut())) {
            let a = track(pl, t - since, &r.state);
            r.step(maze, e.goal, a);
            path.push(r.state.pos);
        }
    }
    Ok(Scored {
        scores: runs.iter().map(|r| maze.score(r.ret)).collect(),
        seconds_per_plan: planning.as_secs_f64() / (calls * eps.len()).max(1) as f64,
        plans: first_plans,
        paths,
        arrivals: runs.iter().map(|r| r.first).collect(),
    })
}

/// The steps at which a plan's ball centre lies inside a wall square: where the controller
/// pushes against a wall, what a blurred (mean) plan does where routes part.
pub fn steps_in_wall(maze: &Maze, plan: &[[f64; TRANSITION]]) -> usize {
    plan.iter().filter(|s| maze.clearance([s[2], s[3]]) < 0.0).count()
}

/// The key columns of planning's metric rows, before the shared ones.
pub const KEYS: [KeyColumn; 4] = [
    ("maze", "the maze: umaze, medium or large"),
    ("task", "single (the layout's fixed goal, Maze2D) or multi (a random goal, Multi2D)"),
    ("study", "main (the table's rows), steps_study, ablation (each variant's change against its family's published planner), or replanning (a closed loop's change against its planner's open loop)"),
    ("episodes", "evaluation episodes the row averages over"),
];

/// A planning metric row. `metric` is `score` (mean of 100 × the normalised return over
/// `episodes`, aggregate `episodes`: one plan each), `score_se` (its standard error),
/// `seconds_per_plan`, `through_wall_share` (the share of plans whose path enters a wall
/// square, see [`steps_in_wall`]) or `in_wall_step_share` (the mean share of a plan's steps
/// inside one), `score_vs_expert` (100 × Σ score / Σ the expert's on the same episodes, with
/// `score_vs_expert_se`), or in study `ablation` `score_change` (the mean change against the
/// family's published planner at the same N, paired by episode, with `score_change_se`), and in
/// study `replanning` the same change of a closed loop against its planner's open loop at N = 1.
/// `model` is `tcfm`, `ddpm`, `tcfm_ref` / `diffuser_ref` (the published planners) or one of
/// their one-departure variants (`tcfm_ref+context_channels`, …), `tcfm+replanning` /
/// `ddpm+replanning` (one-step plans made again every `evaluate.replan_every` control steps), `retrieval` (the expert's
/// nearest windows) or `expert` (D4RL's controller on the true maze: no plan).
#[allow(clippy::too_many_arguments)]
pub fn plan_row(
    maze: MazeKind,
    task: Task,
    model: &str,
    steps: usize,
    seed: u64,
    episodes: usize,
    study: &str,
    metric: &str,
    value: f64,
) -> MetricRow {
    let keys = [("maze", maze.name().into()), ("task", task.name().into()), ("study", study.into()), ("episodes", episodes.into())];
    MetricRow {
        keys: MetricRow::keys_of(&keys),
        model: model.into(),
        sampling_steps: steps as i64,
        seed,
        aggregate: "episodes".into(),
        k: 1,
        metric: metric.into(),
        feature: "plan".into(),
        horizon_min: 0.0,
        value,
    }
}

/// The unit of a planning metric row.
pub fn unit(r: &MetricRow) -> &'static str {
    match r.metric.as_str() {
        "score" | "score_se" | "score_change" | "score_change_se" => "normalised_score",
        "score_vs_expert" | "score_vs_expert_se" => "percent_of_expert",
        "seconds_per_plan" => "s",
        _ => "share",
    }
}

/// The columns both kinds of planning rows start with: maze, task, model, sampling steps, seed.
fn key_columns<R>(rows: &[R], key: fn(&R) -> (MazeKind, Task, &str, i64, u64)) -> (Vec<Field>, Vec<ArrayRef>) {
    let fields = vec![
        Field::new("maze", DataType::Utf8, false),
        Field::new("task", DataType::Utf8, false),
        Field::new("model", DataType::Utf8, false),
        Field::new("sampling_steps", DataType::Int64, false),
        Field::new("seed", DataType::UInt64, false),
    ];
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(rows.iter().map(|r| key(r).0.name()))),
        Arc::new(StringArray::from_iter_values(rows.iter().map(|r| key(r).1.name()))),
        Arc::new(StringArray::from_iter_values(rows.iter().map(|r| key(r).2))),
        Arc::new(Int64Array::from_iter_values(rows.iter().map(|r| key(r).3))),
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| key(r).4))),
    ];
    (fields, cols)
}

/// One episode of the main study (`evaluate/episodes.{parquet,json}`): where its score came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRow {
    pub maze: MazeKind,
    pub task: Task,
    /// `tcfm`, `ddpm`, `retrieval` or `expert`.
    pub model: String,
    pub sampling_steps: i64,
    pub seed: u64,
    /// The episode's index (its reset seed is derived from it and `seed`).
    pub episode: u64,
    pub start_x: f64,
    pub start_y: f64,
    pub goal_x: f64,
    pub goal_y: f64,
    /// Moves on the expert's grid path from the start's cell to the goal's (0: the same cell).
    pub maze_moves: i64,
    pub score: f64,
    /// The first control step after which the ball lay within the goal's 0.5 disc; None: never.
    pub steps_to_goal: Option<i64>,
    /// Steps of the plan whose position lies inside a wall square; None for the expert (no plan).
    pub plan_steps_in_wall: Option<i64>,
}

pub fn episodes_to_batch(rows: &[EpisodeRow]) -> Result<RecordBatch> {
    let (mut fields, mut cols) = key_columns(rows, |r| (r.maze, r.task, &r.model, r.sampling_steps, r.seed));
    fields.extend([
        Field::new("episode", DataType::UInt64, false),
        Field::new("start_x", DataType::Float64, false),
        Field::new("start_y", DataType::Float64, false),
        Field::new("goal_x", DataType::Float64, false),
        Field::new("goal_y", DataType::Float64, false),
        Field::new("maze_moves", DataType::Int64, false),
        Field::new("score", DataType::Float64, false),
        Field::new("steps_to_goal", DataType::Int64, true),
        Field::new("plan_steps_in_wall", DataType::Int64, true),
    ]);
    let f = |f: &dyn Fn(&EpisodeRow) -> f64| -> ArrayRef { Arc::new(Float64Array::from_iter_values(rows.iter().map(f))) };
    cols.extend::<Vec<ArrayRef>>(vec![
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.episode))),
        f(&|r| r.start_x),
        f(&|r| r.start_y),
        f(&|r| r.goal_x),
        f(&|r| r.goal_y),
        Arc::new(Int64Array::from_iter_values(rows.iter().map(|r| r.maze_moves))),
        f(&|r| r.score),
        Arc::new(Int64Array::from_iter(rows.iter().map(|r| r.steps_to_goal))),
        Arc::new(Int64Array::from_iter(rows.iter().map(|r| r.plan_steps_in_wall))),
    ]);
    Ok(RecordBatch::try_new(Arc::new(Schema::new(fields)), cols)?)
}

/// Plans and executed paths of a few episodes, for the pictures.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MapEpisode {
    pub maze: MazeKind,
    pub start: [f64; 2],
    pub goal: [f64; 2],
    /// (model, sampling steps (retrieval: 0), plan positions, executed positions).
    pub plans: Vec<(String, usize, Vec<[f64; 2]>, Vec<[f64; 2]>)>,
}

/// The retrieval baseline's `model` name in the rows (sampling steps 0: it samples nothing).
pub const RETRIEVAL: &str = "retrieval";

/// The suffix of a main planner's rows when its one-step plans are made again in closed loop
/// (`evaluate.replan_every`): `tcfm+replanning`, `ddpm+replanning`.
pub const REPLANNING: &str = "+replanning";

/// The closed-loop rows' name of a main planner (`tcfm` → `tcfm+replanning`).
pub fn replanning_name(model: &str) -> String {
    format!("{model}{REPLANNING}")
}

/// Scores of one model at N steps over the episodes, with the time per plan.
struct Scored {
    scores: Vec<f64>,
    seconds_per_plan: f64,
    plans: Vec<Vec<[f64; TRANSITION]>>,
    paths: Vec<Vec<[f64; 2]>>,
    arrivals: Vec<Option<usize>>,
}

fn score(maze: &Maze, p: &Planner, eps: &[Episode], steps: usize, seed: u64) -> Result<Scored> {
    let starts: Vec<[f64; 4]> = eps.iter().map(|e| e.start.obs()).collect();
    let goals: Vec<[f64; 2]> = eps.iter().map(|e| e.goal).collect();
    let t0 = std::time::Instant::now();
    let plans = p.plan(&starts, &goals, steps, seed)?;
    Ok(follow_all(maze, plans, eps, t0))
}

/// Follows each episode's plan; the time per plan is counted from `t0` (planning started).
fn follow_all(maze: &Maze, plans: Vec<Vec<[f64; TRANSITION]>>, eps: &[Episode], t0: std::time::Instant) -> Scored {
    let seconds_per_plan = t0.elapsed().as_secs_f64() / eps.len().max(1) as f64;
    let followed: Vec<(f64, Option<usize>, Vec<[f64; 2]>)> = plans.par_iter().zip(eps).map(|(pl, e)| follow(maze, pl, e)).collect();
    let scores = followed.iter().map(|f| maze.score(f.0)).collect();
    let arrivals = followed.iter().map(|f| f.1).collect();
    let paths = followed.into_iter().map(|f| f.2).collect();
    Scored { scores, seconds_per_plan, plans, paths, arrivals }
}

/// Score (mean and standard error over the episodes) and time per plan of one model at N steps.
fn score_rows(
    maze: MazeKind,
    task: Task,
    model: &str,
    steps: usize,
    seed: u64,
    study: &str,
    scores: &[f64],
    seconds: Option<f64>,
) -> Vec<MetricRow> {
    let (m, se) = mean_se(scores);
    let row = |metric: &str, value: f64| plan_row(maze, task, model, steps, seed, scores.len(), study, metric, value);
    let mut rows = vec![row("score", m), row("score_se", se)];
    rows.extend(seconds.map(|s| row("seconds_per_plan", s)));
    rows
}

/// The retrieval baseline over the train windows of maze `k` (none when `retrieval_k` is 0).
fn load_retrieval(cfg: &PlanningConfig, sim_dir: &Path, k: MazeKind) -> Result<Option<Retrieval>> {
    Ok(match cfg.evaluate.retrieval_k {
        0 => None,
        n => {
            let (stream, paths) = dataset::read_stream(&sim_dir.join(k.name()).join("stream.parquet"))?;
            let train =
                dataset::windows_in(cfg.data.windows, &stream, &paths, 0, dataset::train_rows(&paths, cfg.data.val_share), k.horizon(), 0);
            Some(Retrieval::new(stream, train, k.horizon(), n, cfg.models.pins))
        }
    })
}

/// The sampling-steps study (single goal, the first episodes) and the map episodes' plans.
fn steps_study_and_maps(
    cfg: &PlanningConfig,
    maze: &Maze,
    planners: &[Planner],
    retrieval: Option<&Retrieval>,
    rows: &mut Vec<MetricRow>,
    maps: &mut Vec<MapEpisode>,
) -> Result<()> {
    let (seed, k) = (cfg.evaluate.seed, maze.kind);
    let eps = episodes(maze, Task::Single, cfg.evaluate.steps_study_episodes.max(cfg.evaluate.map_episodes), seed);
    let study = &eps[..cfg.evaluate.steps_study_episodes.min(eps.len())];
    for p in planners {
        for &n in cfg.evaluate.steps_study.iter().filter(|&&n| n <= p.max_steps()) {
            let sc = score(maze, p, study, n, seed)?;
            rows.extend(score_rows(k, Task::Single, &p.name, n, seed, "steps_study", &sc.scores, Some(sc.seconds_per_plan)));
        }
    }
    for e in eps.iter().take(cfg.evaluate.map_episodes) {
        let mut plans = Vec::new();
        let mut drawn = |model: &str, n: usize, sc: Scored| {
            plans.push((model.to_string(), n, sc.plans[0].iter().map(|x| [x[2], x[3]]).collect(), sc.paths[0].clone()))
        };
        for p in planners.iter().filter(|p| p.name == p.model.name()) {
            for n in [1, 2] {
                drawn(&p.name, n, score(maze, p, std::slice::from_ref(e), n, seed)?);
            }
        }
        if let Some(r) = retrieval {
            drawn(RETRIEVAL, 0, follow_all(maze, vec![r.plan(e.start.obs(), e.goal)], std::slice::from_ref(e), std::time::Instant::now()));
        }
        maps.push(MapEpisode { maze: k, start: e.start.pos, goal: e.goal, plans });
    }
    Ok(())
}

/// How much of the plans lies inside walls: the share of plans whose path enters a wall square,
/// and the mean share of their steps inside one (`inside`: each plan's steps in walls).
fn wall_rows(
    k: MazeKind,
    task: Task,
    model: &str,
    n: usize,
    seed: u64,
    inside: &[usize],
    plans: &[Vec<[f64; TRANSITION]>],
) -> Vec<MetricRow> {
    let count = plans.len().max(1) as f64;
    let through = inside.iter().filter(|&&c| c > 0).count() as f64 / count;
    let step_share = inside.iter().zip(plans).map(|(&c, pl)| c as f64 / pl.len().max(1) as f64).sum::<f64>() / count;
    [("through_wall_share", through), ("in_wall_step_share", step_share)]
        .map(|(metric, value)| plan_row(k, task, model, n, seed, plans.len(), "main", metric, value))
        .to_vec()
}

/// The evaluation's artefacts: map episodes, metric rows and episode rows (parquet and JSON).
fn write_outputs(out: &Path, rows: &[MetricRow], maps: &[MapEpisode], per_episode: &[EpisodeRow]) -> Result<()> {
    crate::engine::util::write_json_atomic(&out.join("maps.json"), &maps)?;
    crate::engine::metrics::write_metrics(out, rows, &KEYS, &unit)?;
    crate::engine::parquet::write_parquet_atomic(&out.join("episodes.parquet"), &episodes_to_batch(per_episode)?)?;
    crate::engine::util::write_json_atomic(&out.join("episodes.json"), &per_episode)?;
    Ok(())
}

/// The expert on the episodes, replanning for each (a fresh controller): the ceiling the plans
/// are measured against (D4RL's ref_max protocol does not replan). Score and arrival per episode.
fn expert_scores(maze: &Maze, eps: &[Episode], seed: u64) -> Vec<(f64, Option<usize>)> {
    eps.par_iter()
        .enumerate()
        .map(|(i, e)| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ i as u64);
            let (ret, first) = expert::run_episode(maze, &mut expert::WaypointController::default(), e.start, e.goal, &mut rng);
            (maze.score(ret), first)
        })
        .collect()
}

/// What plans in the main study: the expert (no plan, the ceiling), a U-Net at N steps, one of
/// our U-Nets at one step planning again every `replan_every` control steps, or the retrieval
/// baseline.
enum Planning<'a> {
    Expert,
    Unet(&'a Planner, usize),
    Replanning(&'a Planner, usize),
    Retrieval(&'a Retrieval),
}

/// The main study of one maze and task: every model on the same episodes (one seed), its
/// metric rows and one row per episode.
#[allow(clippy::too_many_arguments)]
fn main_study(
    cfg: &PlanningConfig,
    maze: &Maze,
    task: Task,
    planners: &[Planner],
    retrieval: Option<&Retrieval>,
    per_episode: &mut Vec<EpisodeRow>,
    t0: std::time::Instant,
) -> Result<Vec<MetricRow>> {
    let (k, seed) = (maze.kind, cfg.evaluate.seed);
    let eps = episodes(maze, task, cfg.evaluate.episodes, seed);
    let moves: Vec<i64> = eps.iter().map(|e| expert::maze_moves(maze, e.start.pos, e.goal) as i64).collect();
    let episode_row = |i: usize, model: &str, n: usize, score: f64, arrived: Option<usize>, in_wall: Option<usize>| {
        let e = &eps[i];
        let ([start_x, start_y], [goal_x, goal_y]) = (e.start.pos, e.goal);
        let (steps_to_goal, plan_steps_in_wall) = (arrived.map(|t| t as i64), in_wall.map(|c| c as i64));
        let (sampling_steps, episode, maze_moves) = (n as i64, i as u64, moves[i]);
        EpisodeRow {
            maze: k,
            task,
            model: model.into(),
            sampling_steps,
            seed,
            episode,
            start_x,
            start_y,
            goal_x,
            goal_y,
            maze_moves,
            score,
            steps_to_goal,
            plan_steps_in_wall,
        }
    };
    let mut models = vec![Planning::Expert];
    models.extend(planners.iter().flat_map(|p| [1, p.max_steps()].map(|n| Planning::Unet(p, n))));
    if cfg.evaluate.replan_every > 0 {
        models.extend(planners.iter().filter(|p| is_main(&p.name, p.model)).map(|p| Planning::Replanning(p, cfg.evaluate.replan_every)));
    }
    models.extend(retrieval.map(Planning::Retrieval));
    crate::engine::metrics::score_models(
        &models,
        &[seed],
        |_| true,
        |m, seed| {
            let (model, n, sc) = match m {
                Planning::Expert => {
                    let expert = expert_scores(maze, &eps, seed);
                    per_episode.extend(expert.iter().enumerate().map(|(i, &(sc, first))| episode_row(i, "expert", 0, sc, first, None)));
                    let scores: Vec<f64> = expert.into_iter().map(|(sc, _)| sc).collect();
                    return Ok(score_rows(k, task, "expert", 0, seed, "main", &scores, None));
                }
                Planning::Unet(p, n) => (p.name.clone(), *n, score(maze, p, &eps, *n, seed)?),
                Planning::Replanning(p, every) => {
                    // Round r plans with seed + r: round 0 is the open-loop one-step plan.
                    let sc = closed_loop(maze, &eps, *every, |obs, goals, round| p.plan(obs, goals, 1, seed.wrapping_add(round)))?;
                    (replanning_name(&p.name), 1, sc)
                }
                Planning::Retrieval(r) => {
                    let t1 = std::time::Instant::now();
                    let plans = eps.par_iter().map(|e| r.plan(e.start.obs(), e.goal)).collect();
                    (RETRIEVAL.to_string(), 0, follow_all(maze, plans, &eps, t1))
                }
            };
            let model = model.as_str();
            let mut rows = score_rows(k, task, model, n, seed, "main", &sc.scores, Some(sc.seconds_per_plan));
            // A closed loop's first plan is the open-loop one: its wall rows would repeat those.
            let inside: Option<Vec<usize>> =
                (!matches!(m, Planning::Replanning(..))).then(|| sc.plans.iter().map(|pl| steps_in_wall(maze, pl)).collect());
            let wall = |i: usize| inside.as_ref().map(|v| v[i]);
            per_episode.extend((0..eps.len()).map(|i| episode_row(i, model, n, sc.scores[i], sc.arrivals[i], wall(i))));
            if let Some(inside) = &inside {
                rows.extend(wall_rows(k, task, model, n, seed, inside, &sc.plans));
            }
            let (m, se) = mean_se(&sc.scores);
            let ms = sc.seconds_per_plan * 1e3;
            println!(
                "evaluate: {} {} {model} N={n}: score {m:.1} ± {se:.1} ({ms:.1} ms per plan) after {:.0} s",
                k.name(),
                task.name(),
                t0.elapsed().as_secs_f64()
            );
            Ok(rows)
        },
    )
}

/// Whether the planner whose rows are called `name` is one of the maze's main planners (`tcfm`,
/// `ddpm`), not a published one or a variant.
fn is_main(name: &str, model: Generative) -> bool {
    name == model.name()
}

/// A maze's planners: the main models, then (ablation mazes) the published planners and each
/// variant's families.
fn load_planners(cfg: &PlanningConfig, train_dir: &Path, k: MazeKind) -> Result<Vec<Planner>> {
    let mut planners: Vec<Planner> = Generative::ALL.iter().map(|&g| Planner::load(cfg, train_dir, k, g)).collect::<Result<_>>()?;
    for v in ablation::variants(cfg, k) {
        for g in v.models() {
            planners.push(Planner::load_set(cfg, &train_dir.join(v.set_name(k)), g, v.model_name(g))?);
        }
    }
    Ok(planners)
}

/// Rows from the main study's episodes of one maze and task: each planner's score relative to
/// the replanning expert's on the same episodes (`score_vs_expert`, 100 = the expert, with
/// `score_vs_expert_se`), and each ablation variant's change against its family's published
/// planner at the same N, paired by episode (`score_change`, `score_change_se`, study `ablation`);
/// a closed loop's change against its planner's open loop at N = 1 is study `replanning`.
/// `planners`: (row name, family, N = T) of each.
pub(super) fn paired_rows(
    k: MazeKind,
    task: Task,
    seed: u64,
    planners: &[(&str, Generative, usize)],
    eps: &[EpisodeRow],
    rows: &mut Vec<MetricRow>,
) {
    let of = |model: &str, n: i64| episode_scores(eps, k, task, model, n);
    let expert = of("expert", 0);
    let mut runs: Vec<(&str, i64, Option<&str>)> = vec![(RETRIEVAL, 0, None)];
    for &(name, model, t) in planners {
        let family = ablation::reference_name(model);
        let vs = (name != family).then_some(family);
        runs.extend([1, t as i64].map(|n| (name, n, vs)));
    }
    // Closed loop (when it ran): against the expert, and against the same planner's open loop.
    let replanned: Vec<(String, &str)> = planners.iter().filter(|p| is_main(p.0, p.1)).map(|p| (replanning_name(p.0), p.0)).collect();
    for (model, n, against, study) in runs
        .into_iter()
        .map(|(m, n, a)| (m, n, a, "ablation"))
        .chain(replanned.iter().map(|(m, open)| (m.as_str(), 1, Some(*open), "replanning")))
    {
        let mine = of(model, n);
        if mine.is_empty() {
            continue;
        }
        let row =
            |study: &str, pairs: usize, metric: &str, value: f64| plan_row(k, task, model, n as usize, seed, pairs, study, metric, value);
        if let Some((r, se, pairs)) = relative_to(&mine, &expert) {
            rows.extend([row("main", pairs, "score_vs_expert", 100.0 * r), row("main", pairs, "score_vs_expert_se", 100.0 * se)]);
        }
        if let Some((d, se, pairs)) = against.and_then(|f| paired_difference(&mine, &of(f, n))) {
            rows.extend([row(study, pairs, "score_change", d), row(study, pairs, "score_change_se", se)]);
        }
    }
}

/// The value of one planning metric row, if the rows hold it.
pub(super) fn find(rows: &[MetricRow], maze: MazeKind, task: Task, model: &str, steps: i64, study: &str, metric: &str) -> Option<f64> {
    rows.iter()
        .find(|r| {
            r.key("maze") == maze.name()
                && r.key("task") == task.name()
                && r.model == model
                && r.sampling_steps == steps
                && r.key("study") == study
                && r.metric == metric
        })
        .map(|r| r.value)
}

/// A metric row's value and its standard error's (`<metric>_se`), if the rows hold both.
pub(super) fn find_se(
    rows: &[MetricRow],
    maze: MazeKind,
    task: Task,
    model: &str,
    steps: i64,
    study: &str,
    metric: &str,
) -> Option<(f64, f64)> {
    find(rows, maze, task, model, steps, study, metric).zip(find(rows, maze, task, model, steps, study, &format!("{metric}_se")))
}

/// The episodes' scores of one planner at N steps, keyed by (seed, episode).
pub(super) fn episode_scores(eps: &[EpisodeRow], k: MazeKind, task: Task, model: &str, n: i64) -> BTreeMap<(u64, u64), f64> {
    eps.iter()
        .filter(|e| e.maze == k && e.task == task && e.model == model && e.sampling_steps == n)
        .map(|e| ((e.seed, e.episode), e.score))
        .collect()
}

/// `a − b` paired by episode: (mean, standard error), where both ran the same episodes.
pub(super) fn paired(eps: &[EpisodeRow], k: MazeKind, task: Task, a: (&str, i64), b: (&str, i64)) -> Option<(f64, f64)> {
    paired_difference(&episode_scores(eps, k, task, a.0, a.1), &episode_scores(eps, k, task, b.0, b.1)).map(|(d, se, _)| (d, se))
}

/// The mean and standard error of `a − b` over the episodes both ran; None unless `a` and `b`
/// hold the same episodes.
fn paired_difference(a: &BTreeMap<(u64, u64), f64>, b: &BTreeMap<(u64, u64), f64>) -> Option<(f64, f64, usize)> {
    if a.is_empty() || a.len() != b.len() {
        return None;
    }
    let d: Vec<f64> = a.iter().map(|(e, v)| b.get(e).map(|w| v - w)).collect::<Option<_>>()?;
    let (m, se) = mean_se(&d);
    Some((m, se, d.len()))
}

/// r = Σ a / Σ e over the keys both hold, its standard error (delta method:
/// sd(a − r e) / (√n · mean e)) and the number of pairs; None without a pair or when the
/// expert's total is not positive. D4RL's normaliser is the expert under another protocol (no
/// replanning after the first episode), so our scores of 150–216 on it cannot be read against
/// the paper's; this ratio can.
pub fn relative_to(a: &BTreeMap<(u64, u64), f64>, e: &BTreeMap<(u64, u64), f64>) -> Option<(f64, f64, usize)> {
    let pairs: Vec<(f64, f64)> = a.iter().filter_map(|(key, &x)| e.get(key).map(|&y| (x, y))).collect();
    let n = pairs.len();
    let (sa, se) = pairs.iter().fold((0.0, 0.0), |(p, q), (x, y)| (p + x, q + y));
    if n == 0 || se <= 0.0 {
        return None;
    }
    let r = sa / se;
    let mean_e = se / n as f64;
    let d: Vec<f64> = pairs.iter().map(|(x, y)| x - r * y).collect();
    let var = if n > 1 { d.iter().map(|v| v * v).sum::<f64>() / (n - 1) as f64 } else { 0.0 };
    Some((r, (var / n as f64).sqrt() / mean_e, n))
}

pub fn run(cfg: &PlanningConfig, sim_dir: &Path, train_dir: &Path, out: &Path) -> Result<StageSummary> {
    let t0 = std::time::Instant::now();
    let mut s = StageSummary::new("evaluate");
    let (mut rows, mut maps, mut per_episode) = (Vec::new(), Vec::new(), Vec::new());
    for &k in &cfg.run.mazes {
        let maze = Maze::new(k);
        let planners = load_planners(cfg, train_dir, k)?;
        let retrieval = load_retrieval(cfg, sim_dir, k)?;
        let named: Vec<(&str, Generative, usize)> = planners.iter().map(|p| (p.name.as_str(), p.model, p.max_steps())).collect();
        for &task in &cfg.run.tasks {
            s.rows_in += cfg.evaluate.episodes as u64;
            rows.extend(main_study(cfg, &maze, task, &planners, retrieval.as_ref(), &mut per_episode, t0)?);
            paired_rows(k, task, cfg.evaluate.seed, &named, &per_episode, &mut rows);
        }
        // The steps study: ours and the published planners (N = 1 … T), not every variant.
        let studied: Vec<Planner> = planners.into_iter().filter(|p| !p.name.contains('+')).collect();
        steps_study_and_maps(cfg, &maze, &studied, retrieval.as_ref(), &mut rows, &mut maps)?;
        s.add("mazes", 1);
    }
    s.rows_out = rows.len() as u64;
    write_outputs(out, &rows, &maps, &per_episode)?;
    s.add("episode_rows", per_episode.len() as u64);
    s.seconds = t0.elapsed().as_secs_f64();
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::models::cfm::{Cfm, CfmPrediction};
    use crate::engine::models::unet::UnetConfig;

    /// The expert's next `len` steps from an observation, as a plan (its first step the observation).
    fn expert_stretch(maze: &Maze, obs: [f64; 4], goal: [f64; 2], len: usize) -> Vec<[f64; TRANSITION]> {
        let (mut st, mut ctl) = (State { pos: [obs[0], obs[1]], vel: [obs[2], obs[3]] }, expert::WaypointController::default());
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        (0..len)
            .map(|_| {
                let (a, _) = ctl.action(maze, &st, goal, &mut rng);
                let step = [a[0], a[1], st.pos[0], st.pos[1], st.vel[0], st.vel[1]];
                maze.step(&mut st, a);
                step
            })
            .collect()
    }

    #[test]
    fn a_closed_loop_plans_again_from_where_the_ball_is() {
        // Plans that reach only 40 steps ahead: followed once, the ball stops short of far
        // goals; planned again every 25 steps from the reached state, it gets there.
        let maze = Maze::new(MazeKind::Umaze);
        let eps = episodes(&maze, Task::Multi, 12, 5);
        let mut rounds = Vec::new();
        let mut short = |obs: &[[f64; 4]], goals: &[[f64; 2]], round: u64| -> Result<Vec<Vec<[f64; TRANSITION]>>> {
            rounds.push(round);
            Ok(obs.iter().zip(goals).map(|(o, g)| expert_stretch(&maze, *o, *g, 40)).collect())
        };
        let open = closed_loop(&maze, &eps, 0, &mut short).unwrap();
        let closed = closed_loop(&maze, &eps, 25, &mut short).unwrap();
        assert_eq!(rounds, [[0].as_slice(), &(0..12).collect::<Vec<u64>>()].concat(), "one round open loop, 300 / 25 closed");
        // Open loop is `follow` of the first plans, bit for bit.
        for (i, e) in eps.iter().enumerate() {
            let (ret, first, path) = follow(&maze, &open.plans[i], e);
            assert_eq!((maze.score(ret), first, &path), (open.scores[i], open.arrivals[i], &open.paths[i]));
            assert_eq!(closed.plans[i], open.plans[i], "round 0 plans from the start");
            assert_eq!(closed.paths[i].len(), maze.kind.episode_steps() + 1);
        }
        let arrived = |s: &Scored| s.arrivals.iter().filter(|a| a.is_some()).count();
        assert_eq!(arrived(&closed), eps.len(), "planned again, every episode reaches its goal");
        assert!(arrived(&open) < eps.len() / 2, "followed once, most stop short ({} arrived)", arrived(&open));
        let expert: f64 = expert_scores(&maze, &eps, 0).iter().map(|e| e.0).sum();
        let total: f64 = closed.scores.iter().sum();
        assert!(total > 0.8 * expert, "closed loop {total:.0} against the expert's {expert:.0}");
    }

    #[test]
    fn following_the_experts_own_path_scores_like_the_expert() {
        // A plan made of the expert's trajectory (as a perfect planner would produce) must be
        // followed to the goal by the gain-1 tracking controller.
        let maze = Maze::new(MazeKind::Umaze);
        let eps = episodes(&maze, Task::Single, 20, 3);
        let (mut got, mut crossing) = (Vec::new(), 0usize);
        for (i, e) in eps.iter().enumerate() {
            let mut rng = ChaCha8Rng::seed_from_u64(i as u64);
            let (mut st, mut ctl) = (e.start, expert::WaypointController::default());
            let mut plan = vec![];
            for _ in 0..maze.kind.episode_steps() {
                let (a, _) = ctl.action(&maze, &st, e.goal, &mut rng);
                plan.push([a[0], a[1], st.pos[0], st.pos[1], st.vel[0], st.vel[1]]);
                maze.step(&mut st, a);
            }
            assert_eq!(steps_in_wall(&maze, &plan), 0, "episode {i}: the expert's own path never enters a wall");
            // The straight line from the start to the goal (the blur of routes around a wall)
            // does wherever a wall stands between them.
            let line: Vec<[f64; TRANSITION]> = (0..=50)
                .map(|t| {
                    let f = t as f64 / 50.0;
                    [
                        0.0,
                        0.0,
                        e.start.pos[0] + f * (e.goal[0] - e.start.pos[0]),
                        e.start.pos[1] + f * (e.goal[1] - e.start.pos[1]),
                        0.0,
                        0.0,
                    ]
                })
                .collect();
            crossing += (steps_in_wall(&maze, &line) > 0) as usize;
            got.push(maze.score(follow(&maze, &plan, e).0));
        }
        // U-Maze's goal lies behind the middle wall from most of its cells.
        assert!(crossing >= eps.len() / 2, "{crossing} of {} straight lines cross a wall", eps.len());
        let (m, _) = mean_se(&got);
        assert!(m > 80.0, "following the expert's plan scores {m:.1}");
        // Standing still (a plan that stays at the start) scores far less.
        let still: Vec<f64> =
            eps.iter().map(|e| maze.score(follow(&maze, &vec![[0.0, 0.0, e.start.pos[0], e.start.pos[1], 0.0, 0.0]; 128], e).0)).collect();
        assert!(mean_se(&still).0 < m - 40.0);
    }

    #[test]
    fn with_the_plan_context_a_one_step_plan_uses_its_pins_and_without_it_does_not() {
        // The finding behind `PlanContext`: trained alike, Diffuser's six channels give one-step
        // plans at the maze's centre whatever the pins say, while the clock and the ends give
        // plans along the expert's path between them. Planned through `Planner`, as evaluation does.
        use crate::engine::models::train::{train, TrainConfig, TrainPath};
        let maze = Maze::new(MazeKind::Umaze);
        let s = expert::generate(&maze, 30_000, &mut ChaCha8Rng::seed_from_u64(1));
        let paths = dataset::segment(&maze, &s);
        let h = 32;
        let w = dataset::windows(&paths, h, 2000);
        let lim = dataset::Limits::fit(&s);
        let held = &w[w.len() - 64..];
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = PlanningConfig::default();
        cfg.models.eval_batch = 64;
        let mut err = Vec::new();
        for ctx in [dataset::PlanContext::Diffuser, dataset::PlanContext::ClockAndEnds] {
            let unet = UnetConfig {
                dim: 8,
                dim_mults: vec![1, 2],
                n_groups: 4,
                lstm_dim: 8,
                transition_dim: ctx.channels(),
                history_dim: 0,
                global_dim: 0,
                ..UnetConfig::default()
            };
            let tc = TrainConfig { steps: 600, batch_size: 32, lr: 1e-3, val_every: 0, checkpoint_every: 600, ..TrainConfig::default() };
            let pins = dataset::PlanPins::Observations;
            let (ws, vs) = (dataset::window_set(&s, &lim, &w, h, ctx, pins), dataset::window_set(&s, &lim, &w[..16], h, ctx, pins));
            let mdir = dir.path().join(format!("{ctx:?}")).join(maze.kind.name()).join(Generative::Tcfm.name());
            train(
                &Cfm { prediction: CfmPrediction::Data, ..Cfm::default() },
                &unet,
                &tc,
                &ws,
                &vs,
                crate::engine::models::DeviceKind::Flex,
                TrainPath::Fused,
                &mdir,
                false,
            )
            .unwrap();
            let card = ModelCard {
                model: Generative::Tcfm,
                unet,
                horizon: h,
                ddpm_timesteps: 8,
                cfm_prediction: CfmPrediction::Data,
                domain: super::super::PlanningCard { maze: maze.kind, limits: lim.clone(), context: ctx, pins },
            };
            crate::engine::util::write_json_atomic(&mdir.join("model.json"), &card).unwrap();
            let p = Planner::load(&cfg, &dir.path().join(format!("{ctx:?}")), maze.kind, Generative::Tcfm).unwrap();
            let starts: Vec<[f64; 4]> = held.iter().map(|x| s.obs[x.start]).collect();
            let goals: Vec<[f64; 2]> = held.iter().map(|x| [s.obs[x.start + h - 1][0], s.obs[x.start + h - 1][1]]).collect();
            // Planning pins what training pinned: the held windows' own entries, but for the
            // goal's velocity (0 when planning, where it is pinned).
            for pins in [dataset::PlanPins::Observations, dataset::PlanPins::GoalPosition, dataset::PlanPins::Positions] {
                let (f, mask) = (ctx.channels(), dataset::pin_mask(h, ctx, pins));
                let (pv, hw) = (pin_values(&lim, ctx, pins, h, &starts, &goals), dataset::window_set(&s, &lim, held, h, ctx, pins));
                assert_eq!(hw.pin_mask.as_deref(), Some(&mask[..]), "training pins what planning pins");
                for (i, (a, b)) in pv.iter().zip(&hw.future).enumerate() {
                    let (k, d) = ((i / f) % h, i % f);
                    match (mask[i % (h * f)] > 0.5, k == h - 1 && (4..6).contains(&d)) {
                        (true, false) => assert!((a - b).abs() < 1e-6, "entry {d} of step {k}: planning pins {a}, training pinned {b}"),
                        (true, true) => assert!((lim.denormalise(d, *a as f64)).abs() < 1e-6, "the goal is pinned at rest"),
                        _ => {}
                    }
                }
            }
            let plans = p.plan(&starts, &goals, 1, 0).unwrap();
            let mut e = 0.0;
            for (x, plan) in held.iter().zip(&plans) {
                let a = s.obs[x.start];
                assert!((plan[0][2] - a[0]).abs() < 1e-4 && (plan[0][3] - a[1]).abs() < 1e-4, "the plan starts at its pin");
                for k in 1..h - 1 {
                    let o = s.obs[x.start + k];
                    e += ((plan[k][2] - o[0]).powi(2) + (plan[k][3] - o[1]).powi(2)).sqrt() / (held.len() * (h - 2)) as f64;
                }
            }
            err.push(e);
        }
        let (diffuser, context) = (err[0], err[1]);
        assert!(
            context < 0.5 && context < 0.5 * diffuser,
            "mean distance of one-step plans from the expert's path: {context:.3} cells with the context, {diffuser:.3} without"
        );
    }

    #[test]
    fn retrieval_plans_are_the_experts_own_train_windows_and_reach_the_goal() {
        let maze = Maze::new(MazeKind::Umaze);
        let stream = expert::generate(&maze, 60_000, &mut ChaCha8Rng::seed_from_u64(5));
        let paths = dataset::segment(&maze, &stream);
        let h = maze.kind.horizon();
        let train_rows = dataset::train_rows(&paths, 0.2);
        assert!(train_rows < paths.len(), "the test needs validation paths");
        let eps = episodes(&maze, Task::Multi, 30, 2);
        let mut means = Vec::new();
        for kind in [dataset::PlanWindows::Paths, dataset::PlanWindows::TripsStretched] {
            let train = dataset::windows_in(kind, &stream, &paths, 0, train_rows, h, 0);
            let one = Retrieval::new(stream.clone(), train.clone(), h, 1, dataset::PlanPins::Observations);
            let mut scores = Vec::new();
            for e in &eps {
                let w = one.nearest(e.start.pos, e.goal)[0];
                assert!(w.start + w.rows <= train_rows && train.contains(&w), "{kind:?}: window {w:?} is a train window");
                let plan = one.plan(e.start.obs(), e.goal);
                // Between its pins, the plan is that window of the expert's stream, step for step.
                let steps = dataset::window_steps(&stream, &w, h);
                assert!((1..h - 1).all(|j| plan[j] == steps[j]));
                assert_eq!(steps[h - 1][2..4], dataset::window_end(&stream, &w, h));
                assert_eq!((plan[0][2], plan[h - 1][2..].to_vec()), (e.start.pos[0], vec![e.goal[0], e.goal[1], 0.0, 0.0]));
                // No window starts and ends nearer the pins than the chosen one.
                let d = |w: &dataset::PlanWindow| {
                    let (a, b) = (stream.obs[w.start], dataset::window_end(&stream, w, h));
                    ((a[0] - e.start.pos[0]).hypot(a[1] - e.start.pos[1])).max((b[0] - e.goal[0]).hypot(b[1] - e.goal[1]))
                };
                assert!(train.iter().all(|x| d(x) >= d(&w)));
                scores.push(maze.score(follow(&maze, &plan, e).0));
            }
            // Expert ways between nearby pins are followed to the goal.
            let (m, _) = mean_se(&scores);
            assert!(m > 80.0, "{kind:?}: retrieval scores {m:.1}");
            means.push(m);
            // With k windows the plan is their mean.
            let four = Retrieval::new(stream.clone(), train, h, 4, dataset::PlanPins::Observations);
            let (e, j) = (&eps[0], h / 2);
            let ws = four.nearest(e.start.pos, e.goal);
            assert_eq!(ws.len(), 4);
            let mean = ws.iter().map(|w| dataset::window_steps(&stream, w, h)[j][2]).sum::<f64>() / 4.0;
            assert!((four.plan(e.start.obs(), e.goal)[j][2] - mean).abs() < 1e-12);
        }
        // A trip window ends at rest on a goal, as a plan must: looked up, it does no worse.
        assert!(means[1] >= means[0] - 5.0, "retrieval over paths {:.1}, over stretched trips {:.1}", means[0], means[1]);
    }

    #[test]
    fn episodes_are_reproducible_and_multi_task_goals_vary() {
        let maze = Maze::new(MazeKind::Medium);
        let a = episodes(&maze, Task::Multi, 30, 1);
        let b = episodes(&maze, Task::Multi, 40, 1);
        assert!(a.iter().zip(&b).all(|(x, y)| x.start == y.start && x.goal == y.goal), "more episodes leave the first ones unchanged");
        let goals: std::collections::BTreeSet<(i64, i64)> =
            a.iter().map(|e| (e.goal[0].round() as i64, e.goal[1].round() as i64)).collect();
        assert!(goals.len() > 5);
        assert!(episodes(&maze, Task::Single, 5, 1).iter().all(|e| e.goal == maze.goal_point()));
    }
}
