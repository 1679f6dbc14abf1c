//! Long-horizon planning on Maze2D: simulate (the expert stream, as D4RL made it) → window →
//! train (an unconditional U-Net per maze; T-CFM and the Diffuser-style DDPM) → evaluate (plan
//! once with start and goal pinned by inpainting, follow the plan, D4RL's normalised score) →
//! report. The models, trainer, samplers, pin, stage runner and report rendering are the shared
//! engine's; this folder brings the mazes, the point mass, the expert and the score.

pub mod ablation;
mod claims;
pub mod dataset;
mod evaluate;
pub mod expert;
pub mod maze;
mod report;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Result;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::engine::domain::{Domain, Outcome, RunOptions};
use crate::engine::models::card::{family_outputs, train_families, Families};
use crate::engine::models::train::TrainConfig;
use crate::engine::models::unet::UnetConfig;
use crate::engine::models::Profile;
use crate::engine::pipeline::{run_domain, Stage, StageCall, StageRunner};
use crate::engine::stage::StageSummary;
use maze::{Maze, MazeKind};

pub struct Planning;

/// Which goal an evaluation episode pursues (serde names as in the metric rows).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Task {
    /// Maze2D: the layout's fixed `G` goal.
    Single,
    /// Multi2D: a random goal cell (+ U(−0.1, 0.1)) drawn after the reset.
    Multi,
}

impl Task {
    pub fn name(self) -> &'static str {
        match self {
            Task::Single => "single",
            Task::Multi => "multi",
        }
    }
}

#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct PlanningConfig {
    pub run: RunConfig,
    pub data: DataConfig,
    pub models: ModelsConfig,
    pub evaluate: EvaluateConfig,
    pub ablation: ablation::AblationConfig,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    pub workdir: PathBuf,
    /// Where each report is also copied, as `<reports_dir>/<run-id>/` (none: nothing is
    /// written outside the workdir).
    pub reports_dir: Option<PathBuf>,
    pub mazes: Vec<MazeKind>,
    pub tasks: Vec<Task>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct DataConfig {
    /// Transitions of the expert stream per maze; 0: D4RL's sizes (1M / 2M / 4M).
    pub stream_steps: usize,
    pub seed: u64,
    /// Train windows kept per maze (evenly spaced over all valid starts; 0 = all).
    pub train_windows: usize,
    /// Share of the stream's paths (the last ones) held out for the validation loss.
    pub val_share: f64,
    pub val_windows: usize,
    /// How the stream is cut into windows (see [`dataset::PlanWindows`]).
    pub windows: dataset::PlanWindows,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ModelsConfig {
    pub profile: Profile,
    pub device: crate::engine::models::DeviceKind,
    pub sigma: f64,
    /// What T-CFM's network outputs (see [`crate::engine::models::cfm::CfmPrediction`]).
    pub cfm_prediction: crate::engine::models::cfm::CfmPrediction,
    /// Plans per network call when sampling.
    pub eval_batch: usize,
    /// The channels beside [action | observation] (see [`dataset::PlanContext`]).
    pub context: dataset::PlanContext,
    /// Which observation entries the plan's ends pin (see [`dataset::PlanPins`]).
    pub pins: dataset::PlanPins,
    /// Share of training windows drawn at the time a one-step plan starts from, for both
    /// models (T-CFM t = 0, DDPM T − 1; see [`crate::engine::models::cfm::one_step_times`]); 0: uniform.
    pub one_step_share: f64,
    /// The U-Net; `transition_dim` is the context's channels, no LSTM, no global vector (set by the domain).
    pub unet: UnetConfig,
    pub train: TrainConfig,
    /// Optimiser steps per maze (overrides `train.steps`; the horizons differ threefold).
    pub steps: BTreeMap<MazeKind, usize>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct EvaluateConfig {
    /// Evaluation episodes per maze, task, model and step count (fresh resets, never in the data).
    pub episodes: usize,
    pub seed: u64,
    /// Sampling steps of the study (DDPM's capped at its T); the main table uses 1 and T.
    pub steps_study: Vec<usize>,
    pub steps_study_episodes: usize,
    /// Episodes drawn on each maze's picture.
    pub map_episodes: usize,
    /// The retrieval baseline (no network): a plan is the mean of the `retrieval_k` train
    /// windows (cut as `data.windows` cuts them) whose first and last plan positions lie nearest
    /// the pinned start and goal; 0 leaves it out.
    pub retrieval_k: usize,
    /// Closed loop: our planners' one-step plans made again from the reached state every this
    /// many control steps (rows `tcfm+replanning`, `ddpm+replanning`, beside the open-loop
    /// protocol the paper's tables use); 0 leaves it out.
    pub replan_every: usize,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self { workdir: "work/planning".into(), reports_dir: None, mazes: MazeKind::ALL.to_vec(), tasks: vec![Task::Single, Task::Multi] }
    }
}
impl Default for DataConfig {
    fn default() -> Self {
        Self { stream_steps: 0, seed: 0, train_windows: 20_000, val_share: 0.05, val_windows: 256, windows: Default::default() }
    }
}
impl Default for ModelsConfig {
    fn default() -> Self {
        Self::profile(Profile::Quick)
    }
}
impl crate::engine::pipeline::ConfigDefaults for PlanningConfig {
    fn with_profile(p: Profile) -> Self {
        Self { models: ModelsConfig::profile(p), ..Self::default() }
    }
}
impl Default for EvaluateConfig {
    fn default() -> Self {
        Self {
            episodes: 100,
            seed: 0,
            steps_study: vec![1, 2, 5, 10, 20, 50, 100, 256],
            steps_study_episodes: 20,
            map_episodes: 3,
            retrieval_k: 1,
            replan_every: 50,
        }
    }
}

impl ModelsConfig {
    pub fn profile(p: Profile) -> Self {
        let unet = UnetConfig { transition_dim: dataset::TRANSITION, history_dim: 0, global_dim: 0, ..UnetConfig::default() };
        match p {
            // Quick's networks trained four times longer (about 1 h 40 min of training for the
            // three mazes on 2 cores): with the plan context the budget binds (Medium single,
            // T-CFM N = 1: 51.6 → 106.7, README). Large trained eight times longer (16,000
            // steps) lowered its validation loss (0.1613 → 0.1559) but not its one-step scores
            // on the validation episodes (2026-12-20, README), so it stays at four.
            Profile::Standard => {
                let q = Self::profile(Profile::Quick);
                let steps = q.steps.iter().map(|(&m, &n)| (m, 4 * n)).collect();
                Self {
                    profile: p,
                    train: TrainConfig { steps: 4 * q.train.steps, val_every: 500, checkpoint_every: 500, ..q.train },
                    steps,
                    ..q
                }
            }
            // Diffuser's Maze2D settings (DIFF-cfg): dim 32, 2e6 steps, batch 32 × 2, lr 2e-4, its
            // six channels (with `data.windows = "paths"`, the published planners of the ablation).
            Profile::Paper => Self {
                profile: p,
                device: Default::default(),
                sigma: 0.0,
                cfm_prediction: crate::engine::models::cfm::CfmPrediction::Velocity,
                eval_batch: 50,
                context: dataset::PlanContext::Diffuser,
                pins: Default::default(),
                one_step_share: 0.0,
                unet,
                train: TrainConfig {
                    steps: 2_000_000,
                    batch_size: 32,
                    accumulate: 2,
                    lr: 2e-4,
                    ema_start: 2000,
                    val_every: 5000,
                    checkpoint_every: 5000,
                    ..TrainConfig::default()
                },
                steps: BTreeMap::new(),
            },
            Profile::Quick => Self {
                profile: p,
                device: Default::default(),
                sigma: 0.0,
                cfm_prediction: crate::engine::models::cfm::CfmPrediction::Data,
                eval_batch: 50,
                context: Default::default(),
                pins: Default::default(),
                // Half the draws where a one-step plan starts: Large, quick budget, T-CFM N = 1
                // 57.0 → 74.4 single, 50.5 → 75.8 multi (2026-12-20, README). Three quarters
                // gained more at the quick budget but not at the standard one (2026-12-20, README).
                one_step_share: 0.5,
                unet: UnetConfig { dim: 16, ..unet },
                train: TrainConfig {
                    steps: 2000,
                    batch_size: 32,
                    accumulate: 1,
                    lr: 1e-3,
                    lr_schedule: crate::engine::models::train::LrSchedule::Cosine,
                    ema_start: 100,
                    val_every: 250,
                    val_windows: 256,
                    checkpoint_every: 250,
                    ..TrainConfig::default()
                },
                steps: BTreeMap::from([(MazeKind::Umaze, 3000), (MazeKind::Medium, 2500), (MazeKind::Large, 2000)]),
            },
        }
    }

    /// The training settings of one maze.
    pub fn train_of(&self, m: MazeKind) -> TrainConfig {
        TrainConfig { steps: self.steps.get(&m).copied().unwrap_or(self.train.steps), ..self.train.clone() }
    }

    /// The U-Net of every maze: the context's channels per step, unconditional (the pin carries start and goal).
    pub fn unet_config(&self) -> UnetConfig {
        UnetConfig { transition_dim: self.context.channels(), history_dim: 0, global_dim: 0, ..self.unet.clone() }
    }
}

impl PlanningConfig {
    pub fn validate(&self) -> Result<()> {
        anyhow::ensure!(!self.run.mazes.is_empty(), "run.mazes: name at least one of umaze, medium, large");
        anyhow::ensure!(!self.run.tasks.is_empty(), "run.tasks: name single, multi or both");
        anyhow::ensure!((0.0..0.5).contains(&self.data.val_share), "data.val_share must lie in [0, 0.5)");
        anyhow::ensure!(self.evaluate.episodes >= 2, "evaluate.episodes must be at least 2 (a standard error needs two)");
        // Each level but the last halves the length and each up level doubles it back.
        let levels = self.models.unet.dim_mults.len();
        anyhow::ensure!((1..=8).contains(&levels), "models.unet.dim_mults: 1 to 8 levels, not {levels}");
        for m in &self.run.mazes {
            let h = m.horizon();
            anyhow::ensure!(
                h % (1 << (levels - 1)) == 0,
                "models.unet.dim_mults: {levels} levels need a horizon divisible by {}, and {}'s is {h}",
                1 << (levels - 1),
                m.name()
            );
        }
        Ok(())
    }

    /// The stream length of one maze.
    pub fn stream_steps(&self, m: MazeKind) -> usize {
        if self.data.stream_steps == 0 {
            m.d4rl_stream_steps()
        } else {
            self.data.stream_steps
        }
    }
}

fn section<T: Serialize>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_default()
}

pub fn resolve_config(opts: &RunOptions) -> Result<PlanningConfig> {
    let mut cfg: PlanningConfig = crate::engine::pipeline::load_config(opts.config.as_deref(), "pipelines/planning.toml", "planning")?;
    if let Some(w) = &opts.workdir {
        cfg.run.workdir = w.clone();
    }
    if let Some(p) = &opts.profile {
        let own = cfg.models.profile;
        Profile::apply(p, &mut cfg.models, own, ModelsConfig::profile)?;
    }
    if let Some(d) = &opts.dataset {
        cfg.run.mazes = match d.as_str() {
            "all" => MazeKind::ALL.to_vec(),
            other => vec![crate::engine::util::parse_serde_name("maze", other).map_err(|e| anyhow::anyhow!("{e}, or `all`"))?],
        };
    }
    if opts.multi_task {
        cfg.run.tasks = vec![Task::Multi];
    }
    cfg.validate()?;
    Ok(cfg)
}

pub const STAGES: &[&str] = &["simulate", "window", "train", "evaluate", "report"];

struct Ctx {
    cfg: PlanningConfig,
    opts: RunOptions,
}

fn mazes_key(cfg: &PlanningConfig) -> String {
    cfg.run.mazes.iter().map(|m| m.name()).collect::<Vec<_>>().join(",")
}

fn stages() -> Vec<Stage<'static, Ctx>> {
    vec![
        Stage::new("simulate", |c: &Ctx, r: &StageRunner, s: &StageCall| {
            let outs: Vec<PathBuf> = c.cfg.run.mazes.iter().map(|m| r.dir(s.name).join(m.name()).join("stream.parquet")).collect();
            let steps: Vec<usize> = c.cfg.run.mazes.iter().map(|&m| c.cfg.stream_steps(m)).collect();
            r.run(s.name, &[&section(&(&c.cfg.data.seed, &steps)), &mazes_key(&c.cfg)], &outs, |dir| simulate_stage(&c.cfg, dir))
        }),
        Stage::new("window", |c: &Ctx, r: &StageRunner, s: &StageCall| {
            let outs: Vec<PathBuf> = c
                .cfg
                .run
                .mazes
                .iter()
                .flat_map(|&m| {
                    let d = r.dir(s.name);
                    ablation::window_kinds(&c.cfg, m)
                        .into_iter()
                        .flat_map(move |kind| ["train", "val"].map(|sp| windows_dir(&d, &c.cfg, m, kind).join(format!("{sp}.parquet"))))
                })
                .collect();
            let sim_dir = r.dir("simulate");
            let kinds: Vec<_> = c.cfg.run.mazes.iter().map(|&m| ablation::window_kinds(&c.cfg, m)).collect();
            let part = (c.cfg.data.train_windows, c.cfg.data.val_share, c.cfg.data.val_windows, c.cfg.data.windows);
            r.run(s.name, &[s.upstream, &section(&part), &section(&kinds)], &outs, |dir| window_stage(&c.cfg, &sim_dir, dir))
        }),
        Stage::new("train", |c: &Ctx, r: &StageRunner, s: &StageCall| {
            let d = r.dir(s.name);
            let mut outs = family_outputs(&d, c.cfg.run.mazes.iter().map(|m| m.name()));
            for &k in &c.cfg.run.mazes {
                for v in ablation::variants(&c.cfg, k) {
                    let set = d.join(v.set_name(k));
                    outs.extend(v.models().iter().map(|m| crate::engine::models::train::model_path(&set.join(m.name()))));
                }
            }
            let (sim_dir, win_dir) = (r.dir("simulate"), r.dir("window"));
            // Evaluation settings are not part of training: changing them retrains nothing.
            let m = &c.cfg.models;
            let part = (&m.unet, &m.train, &m.steps, m.sigma, &m.device, m.cfm_prediction, m.context, m.pins, m.one_step_share);
            let ablate = ablation::fingerprint(&c.cfg);
            r.run(s.name, &[s.upstream, &section(&part), &ablate], &outs, |dir| {
                train_stage(&c.cfg, &sim_dir, &win_dir, dir, c.opts.progress)
            })
        }),
        Stage::new("evaluate", |c: &Ctx, r: &StageRunner, s: &StageCall| {
            let train_dir = r.dir("train");
            let dir = r.dir(s.name);
            let part = (&c.cfg.evaluate, &c.cfg.run.tasks, c.cfg.models.eval_batch);
            r.run(
                s.name,
                &[s.upstream, &section(&part)],
                &["metrics.parquet", "metrics.json", "episodes.parquet", "episodes.json"].map(|f| dir.join(f)),
                |dir| evaluate::run(&c.cfg, &r.dir("simulate"), &train_dir, dir),
            )
        }),
        Stage::report(
            |c: &Ctx| c.cfg.run.reports_dir.as_deref(),
            |c, r, s, dir| report::run(&c.cfg, &r.dir("evaluate"), &r.dir("simulate"), s.upstream, dir),
        ),
    ]
}

impl Domain for Planning {
    fn name(&self) -> &'static str {
        "planning"
    }
    fn about(&self) -> &'static str {
        "long-horizon planning (Maze2D): whole plans generated at once with start and goal pinned, followed by a controller"
    }
    fn stages(&self) -> &'static [&'static str] {
        STAGES
    }
    fn run(&self, opts: &RunOptions) -> Result<Outcome> {
        let cfg = resolve_config(opts)?;
        let workdir = cfg.run.workdir.clone();
        run_domain(&stages(), &Ctx { cfg, opts: opts.clone() }, &workdir, opts)?;
        Ok(Outcome::default())
    }
    fn union_report(&self, opts: &RunOptions, parts: &[PathBuf]) -> Result<()> {
        let mut cfg = resolve_config(opts)?;
        let json = ["metrics.json", "maps.json", "episodes.json"];
        crate::engine::report::union_report(&cfg.run.workdir.clone(), parts, &json, |names, ev, sim, fingerprint, out| {
            cfg.run.mazes = names.iter().map(|n| crate::engine::util::parse_serde_name("maze", n)).collect::<Result<_>>()?;
            report::run(&cfg, ev, sim, fingerprint, out)
        })
    }
}

/// Per maze: the stream's size and the expert's own score (the check on simulator and controller).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SimSummary {
    pub maze: MazeKind,
    pub stream_steps: usize,
    pub paths: usize,
    pub goals_reached: usize,
    /// Normalised score of the expert controller over `expert_episodes` (single goal), by D4RL's
    /// reference protocol (one controller for all episodes, see [`expert::reference_returns`]).
    pub expert_score: f64,
    pub expert_score_se: f64,
    pub expert_episodes: usize,
    pub seconds: f64,
}

/// Mean and standard error (std / √n, Diffuser's `read_results.py`).
pub fn mean_se(v: &[f64]) -> (f64, f64) {
    let (m, sd) = crate::engine::metrics::mean_std(v);
    (m, sd / (v.len().max(1) as f64).sqrt())
}

fn simulate_stage(cfg: &PlanningConfig, dir: &Path) -> Result<StageSummary> {
    let t0 = std::time::Instant::now();
    let mut s = StageSummary::new("simulate");
    for &k in &cfg.run.mazes {
        let t1 = std::time::Instant::now();
        let maze = Maze::new(k);
        let n = cfg.stream_steps(k);
        let stream = expert::generate(&maze, n, &mut ChaCha8Rng::seed_from_u64(cfg.data.seed ^ (k as u64) << 32));
        let paths = dataset::segment(&maze, &stream);
        let out = dir.join(k.name());
        std::fs::create_dir_all(&out)?;
        crate::engine::parquet::write_parquet_atomic(&out.join("stream.parquet"), &dataset::stream_batch(k, &stream, &paths)?)?;
        // D4RL's reference-score protocol: 100 episodes of one controller, the fixed goal.
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.data.seed);
        rng.set_stream(1);
        let scores: Vec<f64> = expert::reference_returns(&maze, 100, &mut rng).iter().map(|&r| maze.score(r)).collect();
        let (m, se) = mean_se(&scores);
        let goals = stream.goal.windows(2).filter(|w| w[0] != w[1]).count();
        let summary = SimSummary {
            maze: k,
            stream_steps: n,
            paths: paths.last().map_or(0, |&p| p as usize + 1),
            goals_reached: goals,
            expert_score: m,
            expert_score_se: se,
            expert_episodes: scores.len(),
            seconds: t1.elapsed().as_secs_f64(),
        };
        println!(
            "simulate: {}: {} steps, {} paths, expert score {:.1} ± {:.1} by D4RL's reference protocol (its ref_max: 100)",
            k.name(),
            n,
            summary.paths,
            m,
            se
        );
        crate::engine::util::write_json_atomic(&out.join("summary.json"), &summary)?;
        s.rows_out += n as u64;
        s.add(&format!("{}_paths", k.name()), summary.paths as u64);
    }
    s.seconds = t0.elapsed().as_secs_f64();
    Ok(s)
}

/// Where the windows of `kind` lie: the main models' kind in the maze's folder, another kind
/// (the ablation's) in a folder of its name inside it.
fn windows_dir(win_dir: &Path, cfg: &PlanningConfig, k: MazeKind, kind: dataset::PlanWindows) -> PathBuf {
    let d = win_dir.join(k.name());
    if kind == cfg.data.windows {
        d
    } else {
        d.join(kind.name())
    }
}

fn window_stage(cfg: &PlanningConfig, sim_dir: &Path, dir: &Path) -> Result<StageSummary> {
    let t0 = std::time::Instant::now();
    let mut s = StageSummary::new("window");
    for &k in &cfg.run.mazes {
        let (stream, paths) = dataset::read_stream(&sim_dir.join(k.name()).join("stream.parquet"))?;
        s.rows_in += paths.len() as u64;
        let h = k.horizon();
        let train_rows = dataset::train_rows(&paths, cfg.data.val_share);
        for kind in ablation::window_kinds(cfg, k) {
            let (train, val) = (
                dataset::windows_in(kind, &stream, &paths, 0, train_rows, h, cfg.data.train_windows),
                dataset::windows_in(kind, &stream, &paths, train_rows, paths.len(), h, cfg.data.val_windows),
            );
            anyhow::ensure!(!train.is_empty(), "{}: the train rows hold no window (no path of {h} steps for windows = \"paths\", no finished trip for \"trips\" or \"trips_stretched\"); generate a longer stream (data.stream_steps)", k.name());
            let out = windows_dir(dir, cfg, k, kind);
            std::fs::create_dir_all(&out)?;
            // Counted under the maze for the main models' windows, under maze_kind for the ablation's.
            let label = if kind == cfg.data.windows { k.name().to_string() } else { format!("{}_{}", k.name(), kind.name()) };
            for (split, w) in [("train", &train), ("val", &val)] {
                crate::engine::parquet::write_parquet_atomic(
                    &out.join(format!("{split}.parquet")),
                    &dataset::windows_batch(k, split, w, h)?,
                )?;
                s.add(&format!("{label}_{split}"), w.len() as u64);
                s.rows_out += w.len() as u64;
            }
        }
    }
    s.seconds = t0.elapsed().as_secs_f64();
    Ok(s)
}

/// Planning's part of a trained model's card: its maze, the data's limits, channels and pins.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PlanningCard {
    pub maze: MazeKind,
    pub limits: dataset::Limits,
    /// Cards written before the context existed describe Diffuser's six channels.
    #[serde(default = "diffuser_context")]
    pub context: dataset::PlanContext,
    /// Cards written before this existed pinned whole observations.
    #[serde(default)]
    pub pins: dataset::PlanPins,
}

/// A trained planning model's card.
pub type ModelCard = crate::engine::models::card::ModelCard<PlanningCard>;

fn diffuser_context() -> dataset::PlanContext {
    dataset::PlanContext::Diffuser
}

fn train_stage(cfg: &PlanningConfig, sim_dir: &Path, win_dir: &Path, dir: &Path, progress: bool) -> Result<StageSummary> {
    let t0 = std::time::Instant::now();
    let mut s = StageSummary::new("train");
    for &k in &cfg.run.mazes {
        let (stream, _) = dataset::read_stream(&sim_dir.join(k.name()).join("stream.parquet"))?;
        let maze = MazeSet { cfg, k, limits: dataset::Limits::fit(&stream), stream, win_dir, dir, progress };
        maze.train(k.name(), ablation::Settings::of(cfg), &crate::engine::models::Generative::ALL, &mut s)?;
        for v in ablation::variants(cfg, k) {
            maze.train(&v.set_name(k), v.settings(), &v.models(), &mut s)?;
        }
    }
    s.seconds = t0.elapsed().as_secs_f64();
    Ok(s)
}

/// One maze's stream, trained into planners of the given settings.
struct MazeSet<'a> {
    cfg: &'a PlanningConfig,
    k: MazeKind,
    stream: expert::Stream,
    limits: dataset::Limits,
    win_dir: &'a Path,
    dir: &'a Path,
    progress: bool,
}

impl MazeSet<'_> {
    /// The `models` families of `settings` into `dir/<name>/<model>` (the network and budget of
    /// `[models]`, its channels the settings' context).
    fn train(&self, name: &str, st: ablation::Settings, models: &[crate::engine::models::Generative], s: &mut StageSummary) -> Result<()> {
        let (k, h) = (self.k, self.k.horizon());
        let wdir = windows_dir(self.win_dir, self.cfg, k, st.windows);
        let tw = dataset::read_windows(&wdir.join("train.parquet"))?;
        let vw = dataset::read_windows(&wdir.join("val.parquet"))?;
        let (ctx, pins, lim) = (st.context, st.pins, &self.limits);
        let (ts, vs) =
            (dataset::window_set(&self.stream, lim, &tw, h, ctx, pins), dataset::window_set(&self.stream, lim, &vw, h, ctx, pins));
        let unet = UnetConfig { transition_dim: ctx.channels(), ..self.cfg.models.unet_config() };
        let set = Families {
            name,
            train_set: &ts,
            val_set: &vs,
            unet: &unet,
            train: &self.cfg.models.train_of(k),
            sigma: self.cfg.models.sigma,
            ddpm_timesteps: k.diffusion_steps(),
            cfm_prediction: st.cfm_prediction,
            one_step_share: st.one_step_share,
            horizon: h,
            models,
            domain: &|_| PlanningCard { maze: k, limits: lim.clone(), context: ctx, pins },
        };
        train_families(&set, self.dir, self.cfg.models.device, self.progress, s)
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_standard_profile_trains_quicks_network_four_times_longer() {
        use crate::engine::models::Profile;
        let (q, st) = (super::ModelsConfig::profile(Profile::Quick), super::ModelsConfig::profile(Profile::Standard));
        for m in [super::MazeKind::Umaze, super::MazeKind::Medium, super::MazeKind::Large] {
            assert_eq!(st.train_of(m).steps, 4 * q.train_of(m).steps, "{m:?}");
        }
        assert!(st.unet == q.unet && st.cfm_prediction == q.cfm_prediction);
    }

    #[test]
    fn a_partly_written_models_section_keeps_its_profiles_other_settings() {
        let text =
            "[models]\nprofile = \"standard\"\n[models.unet]\ndim = 32\n[models.train]\nsteps = 8000\n[models.steps]\nlarge = 4000\n";
        let cfg: super::PlanningConfig = crate::engine::pipeline::parse_config(text).unwrap();
        let mut want = super::ModelsConfig::profile(crate::engine::models::Profile::Standard);
        (want.unet.dim, want.train.steps) = (32, 8000);
        want.steps.insert(super::MazeKind::Large, 4000);
        assert_eq!(cfg.models, want);
        assert_eq!((cfg.models.train_of(super::MazeKind::Large).steps, cfg.models.train_of(super::MazeKind::Umaze).steps), (4000, 12000));
    }

    #[test]
    fn the_committed_config_lists_the_defaults() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/planning.toml");
        let file: super::PlanningConfig = toml::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(file, super::PlanningConfig::default(), "{} differs from the code's defaults", path.display());
    }

    #[test]
    fn the_standard_config_is_the_default_at_the_standard_budget_with_the_ablation_on_medium() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/planning-standard.toml");
        let cfg: super::PlanningConfig = crate::engine::pipeline::parse_config(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let mut want = super::PlanningConfig::default();
        want.run.workdir = "work/planning-standard".into();
        want.models = super::ModelsConfig::profile(crate::engine::models::Profile::Standard);
        want.ablation = super::ablation::AblationConfig {
            mazes: vec![super::MazeKind::Medium],
            variants: super::ablation::AblationVariants::PublishedAndDepartures,
        };
        assert_eq!(cfg, want, "{} is planning.toml's defaults but for the budget and the ablation's mazes", path.display());
        // Medium trains the main pair, the two published planners and their one-departure
        // variants; the other mazes the main pair.
        let names: Vec<String> = super::ablation::variants(&cfg, super::MazeKind::Medium)
            .iter()
            .flat_map(|v| v.models().into_iter().map(move |m| v.model_name(m)))
            .collect();
        assert_eq!(names[..2], ["tcfm_ref", "diffuser_ref"]);
        assert!(names.len() > 2 && names[2..].iter().all(|n| n.contains('+')), "{names:?}");
        assert!(super::ablation::variants(&cfg, super::MazeKind::Large).is_empty());
        // The default writes no `variants` key: runs before it keep their train fingerprint; the
        // published planners alone write it.
        let default = super::PlanningConfig::default();
        assert_eq!(super::ablation::fingerprint(&default), serde_json::to_string(&super::ablation::mazes(&default)).unwrap());
        let mut published = cfg.clone();
        published.ablation.variants = super::ablation::AblationVariants::Published;
        assert_ne!(super::ablation::fingerprint(&published), serde_json::to_string(&super::ablation::mazes(&published)).unwrap());
        assert!(!serde_json::to_string(&default.ablation).unwrap().contains("variants"));
    }

    #[test]
    fn the_declared_stages_are_the_listed_ones() {
        assert_eq!(super::stages().iter().map(|s| s.name).collect::<Vec<_>>(), super::STAGES);
    }

    #[test]
    fn a_deeper_unet_is_accepted_while_its_downsamplings_divide_the_horizons() {
        let mut cfg = super::PlanningConfig::default();
        for (mults, ok) in [(vec![1, 4, 8], true), (vec![1, 4, 8, 8], true), (vec![1; 8], true), (vec![1; 9], false), (vec![], false)] {
            cfg.models.unet.dim_mults = mults.clone();
            assert_eq!(cfg.validate().is_ok(), ok, "dim_mults {mults:?}");
        }
    }
}
