//! Adversarial tracking on the Prisoner Escape world: simulate → window → train → evaluate →
//! report, per dataset (Prisoner-Low / Medium / High). The models, trainer, samplers, metric rows,
//! stage runner and report rendering are the shared engine's; this folder brings the world, its
//! datasets, its baselines and its report layout.

pub mod ablation;
pub mod baselines;
mod claims;
pub mod dataset;
mod evaluate;
mod report;
pub mod sim;
pub mod world;

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::engine::domain::{Domain, Outcome, RunOptions};
use crate::engine::models::card::{family_outputs, train_families, Families};
use crate::engine::models::train::TrainConfig;
use crate::engine::models::unet::UnetConfig;
use crate::engine::models::{Generative, Profile};
use crate::engine::pipeline::{run_domain, Stage, StageCall, StageRunner};
use crate::engine::stage::StageSummary;
use dataset::Dataset;

pub struct Tracking;

#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct TrackingConfig {
    pub run: RunConfig,
    pub simulate: SimulateConfig,
    pub window: WindowConfig,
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
    /// The forest-visibility picture (see `data/prisoner/README.md`).
    pub terrain: PathBuf,
    pub datasets: Vec<Dataset>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct SimulateConfig {
    /// Episode seeds [first, end) of each split (B5: train 0–299, test 500–599; validation is ours).
    pub train_seeds: [u64; 2],
    pub val_seeds: [u64; 2],
    pub test_seeds: [u64; 2],
    /// Episodes this long or longer are discarded, as the reference's collector does ("got stuck").
    pub max_episode_steps: usize,
    pub trackers: sim::Trackers,
    /// "matched" (each dataset's detection ranges scaled to GrAMMI's detection rates) or
    /// "reference" (the reference's factors 3 / 4 / 7); see [`dataset::DetectionRanges`].
    pub detection_ranges: dataset::DetectionRanges,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct WindowConfig {
    /// Every n-th start of a train episode is a window (the reference takes every start).
    pub train_stride: usize,
    /// Every n-th start of a validation or test episode.
    pub eval_stride: usize,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ModelsConfig {
    pub profile: Profile,
    pub device: crate::engine::models::DeviceKind,
    pub sigma: f64,
    /// T-CFM Euler steps of the main evaluation.
    pub sampling_steps: usize,
    pub ddpm_timesteps: usize,
    pub ddpm_sampling_steps: usize,
    /// What T-CFM's network outputs: `velocity` (the reference) or `data` (see [`crate::engine::models::cfm::CfmPrediction`]).
    pub cfm_prediction: crate::engine::models::cfm::CfmPrediction,
    /// Windows per network call when sampling.
    pub eval_batch: usize,
    /// What the network generates (see [`dataset::Target`]): "absolute" (the reference's
    /// normalised positions), "relative", "residual" or "kinematic" (quick and standard).
    pub target: dataset::Target,
    /// Pin the start position where a detection reports it (see [`dataset::FittedTarget::pin_start`]).
    pub pin_detected_start: bool,
    /// Detection tokens also carry their motion to the last detection in readable units
    /// (see [`dataset::FittedTarget::token_motion`]); `unet.history_dim` is then 6, not 3.
    pub token_motion: bool,
    pub unet: UnetConfig,
    pub train: TrainConfig,
    /// T-CFM and DDPM are each trained this many times per dataset (training seeds
    /// `train.seed + r`, in `train/<dataset>/replicas/<r>` beyond the first); evaluation seed `s`
    /// samples training `s mod replicas`, so the seeds' spread holds a retraining's as well as
    /// the draws' (the forecast pipeline's `models.replicas`). The ablation's variants once.
    pub replicas: usize,
}

impl ModelsConfig {
    pub fn profile(p: Profile) -> Self {
        let unet = UnetConfig { transition_dim: 2, history_dim: dataset::TOKEN, global_dim: dataset::GLOBAL, ..UnetConfig::default() };
        match p {
            // Quick's networks trained five times longer, stopping when validation does. With
            // patience 5 (250 steps) a training of High stopped at 1,500 steps with twice its
            // siblings' validation loss while its curve still fell about 1 % per 100 steps
            // (docs/log, 2026-12-25): 20 validations (1,000 steps) ride out such bumps.
            Profile::Standard => {
                let q = Self::profile(Profile::Quick);
                Self { profile: p, train: TrainConfig { steps: 5000, checkpoint_every: 500, patience: 20, ..q.train }, ..q }
            }
            Profile::Paper => Self {
                profile: p,
                device: Default::default(),
                sigma: 0.0,
                sampling_steps: 100,
                ddpm_timesteps: 100,
                ddpm_sampling_steps: 100,
                cfm_prediction: crate::engine::models::cfm::CfmPrediction::Velocity,
                eval_batch: 8,
                target: dataset::Target::Absolute,
                pin_detected_start: false,
                token_motion: false,
                unet,
                replicas: 1,
                train: TrainConfig {
                    steps: 500_000,
                    batch_size: 32,
                    accumulate: 1,
                    lr: 2e-4,
                    ema_start: 2000,
                    val_every: 2000,
                    checkpoint_every: 2000,
                    ..TrainConfig::default()
                },
            },
            Profile::Quick => Self {
                profile: p,
                device: Default::default(),
                sigma: 0.0,
                sampling_steps: 10,
                ddpm_timesteps: 100,
                ddpm_sampling_steps: 10,
                cfm_prediction: crate::engine::models::cfm::CfmPrediction::Data,
                eval_batch: 8,
                // Measured on the validation episodes (docs/log, 2026-12-24): 1–17 % below
                // `relative` at every horizon on every dataset.
                target: dataset::Target::Kinematic,
                pin_detected_start: true,
                token_motion: true,
                unet: UnetConfig { dim: 16, history_dim: dataset::TOKEN + 3, ..unet },
                // Three trainings, as evaluate's three seeds: "two seed std" then spans retraining.
                replicas: 3,
                train: TrainConfig {
                    steps: 1000,
                    batch_size: 32,
                    accumulate: 1,
                    lr: 1e-3,
                    ema_start: 50,
                    val_every: 50,
                    val_windows: 256,
                    checkpoint_every: 100,
                    ..TrainConfig::default()
                },
            },
        }
    }

    pub fn sampling_steps_of(&self, m: Generative) -> usize {
        m.pick(self.sampling_steps, self.ddpm_sampling_steps)
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct EvaluateConfig {
    /// The windows scored: the test episodes (the report) or the validation ones (model choices).
    pub split: EvalSplit,
    /// Results are mean ± std over seeds 0..seeds.
    pub seeds: u64,
    /// Samples per window (the reference: 30).
    pub k: usize,
    /// Test windows scored (evenly spaced over the test split; 0 = all).
    pub eval_windows: usize,
    pub steps_study: Vec<usize>,
    pub steps_study_windows: usize,
    /// Samples per window in the steps study (0: `k`). Mean-of-K ADE is an average over samples,
    /// so fewer samples on more windows estimate it with less noise for the same time.
    pub steps_study_k: usize,
    /// Windows drawn on the report's maps.
    pub map_windows: usize,
    pub particle_filter: baselines::ParticleFilterConfig,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            workdir: "work/tracking".into(),
            reports_dir: None,
            terrain: "data/prisoner/forest.png".into(),
            datasets: Dataset::ALL.to_vec(),
        }
    }
}
impl Default for SimulateConfig {
    fn default() -> Self {
        Self {
            train_seeds: [0, 300],
            val_seeds: [400, 450],
            test_seeds: [500, 600],
            max_episode_steps: 2000,
            trackers: sim::Trackers::default(),
            detection_ranges: dataset::DetectionRanges::default(),
        }
    }
}
impl Default for WindowConfig {
    fn default() -> Self {
        Self { train_stride: 5, eval_stride: 10 }
    }
}
impl Default for ModelsConfig {
    fn default() -> Self {
        Self::profile(Profile::Quick)
    }
}
impl crate::engine::pipeline::ConfigDefaults for TrackingConfig {
    fn with_profile(p: Profile) -> Self {
        Self { models: ModelsConfig::profile(p), ..Self::default() }
    }
}
/// `evaluate.split` (serde names as in the config files).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EvalSplit {
    #[default]
    Test,
    Val,
}

impl EvalSplit {
    /// Its windows' file name in the window stage's dataset folder.
    pub fn file(self) -> &'static str {
        match self {
            EvalSplit::Test => "test.parquet",
            EvalSplit::Val => "val.parquet",
        }
    }
}

impl Default for EvaluateConfig {
    fn default() -> Self {
        Self {
            split: EvalSplit::Test,
            seeds: 3,
            k: 30,
            eval_windows: 150,
            steps_study: vec![1, 2, 5, 10, 20, 50, 100],
            steps_study_windows: 40,
            steps_study_k: 10,
            map_windows: 3,
            particle_filter: Default::default(),
        }
    }
}

impl TrackingConfig {
    pub fn validate(&self) -> Result<()> {
        anyhow::ensure!(!self.run.datasets.is_empty(), "run.datasets: name at least one of low, medium, high");
        for (name, [a, b]) in
            [("train_seeds", self.simulate.train_seeds), ("val_seeds", self.simulate.val_seeds), ("test_seeds", self.simulate.test_seeds)]
        {
            anyhow::ensure!(a < b, "simulate.{name}: [{a}, {b}) is empty");
        }
        let overlap = |x: [u64; 2], y: [u64; 2]| x[0] < y[1] && y[0] < x[1];
        anyhow::ensure!(
            !overlap(self.simulate.train_seeds, self.simulate.test_seeds)
                && !overlap(self.simulate.train_seeds, self.simulate.val_seeds)
                && !overlap(self.simulate.val_seeds, self.simulate.test_seeds),
            "simulate: train, validation and test seeds must be disjoint"
        );
        anyhow::ensure!(self.evaluate.k >= 1 && self.evaluate.seeds >= 1, "evaluate.k and evaluate.seeds must be at least 1");
        anyhow::ensure!(self.models.replicas >= 1, "models.replicas must be at least 1 (the trainings of each model)");
        anyhow::ensure!(self.window.train_stride >= 1 && self.window.eval_stride >= 1, "window strides must be at least 1");
        anyhow::ensure!(
            self.ablation.datasets.is_empty()
                || (self.ablation.k >= 1 && !self.ablation.steps.is_empty() && !self.ablation.steps.contains(&0)),
            "ablation: k must be at least 1 and steps a non-empty list of step counts of at least 1"
        );
        Ok(())
    }

    /// The part of the config a stage depends on, as canonical JSON for its fingerprint.
    fn section<T: Serialize>(v: &T) -> String {
        serde_json::to_string(v).unwrap_or_default()
    }
}

pub fn resolve_config(opts: &RunOptions) -> Result<TrackingConfig> {
    let mut cfg: TrackingConfig = crate::engine::pipeline::load_config(opts.config.as_deref(), "pipelines/tracking.toml", "tracking")?;
    if let Some(w) = &opts.workdir {
        cfg.run.workdir = w.clone();
    }
    if let Some(p) = &opts.profile {
        let own = cfg.models.profile;
        Profile::apply(p, &mut cfg.models, own, ModelsConfig::profile)?;
    }
    if let Some(n) = opts.seeds {
        cfg.evaluate.seeds = n;
    }
    if let Some(d) = &opts.dataset {
        cfg.run.datasets = match d.as_str() {
            "all" => Dataset::ALL.to_vec(),
            other => vec![crate::engine::util::parse_serde_name("dataset", other).map_err(|e| anyhow::anyhow!("{e}, or `all`"))?],
        };
    }
    cfg.validate()?;
    Ok(cfg)
}

pub const STAGES: &[&str] = &["simulate", "window", "train", "evaluate", "report"];

/// What every stage reads: the resolved config and the command line.
struct Ctx {
    cfg: TrackingConfig,
    opts: RunOptions,
}

fn datasets_key(cfg: &TrackingConfig) -> String {
    cfg.run.datasets.iter().map(|d| d.name()).collect::<Vec<_>>().join(",")
}

fn stages() -> Vec<Stage<'static, Ctx>> {
    vec![
        Stage::new("simulate", |c: &Ctx, r: &StageRunner, s: &StageCall| {
            let terrain_fp = crate::engine::util::sha256_file(&c.cfg.run.terrain)
                .with_context(|| format!("reading the terrain {}", c.cfg.run.terrain.display()))?;
            let outs: Vec<PathBuf> = c.cfg.run.datasets.iter().map(|d| r.dir(s.name).join(d.name()).join("episodes.parquet")).collect();
            r.run(s.name, &[&terrain_fp, &TrackingConfig::section(&c.cfg.simulate), &datasets_key(&c.cfg)], &outs, |dir| {
                simulate_stage(&c.cfg, dir)
            })
        }),
        Stage::new("window", |c: &Ctx, r: &StageRunner, s: &StageCall| {
            let outs: Vec<PathBuf> = c
                .cfg
                .run
                .datasets
                .iter()
                .flat_map(|d| ["train", "val", "test"].map(|sp| r.dir(s.name).join(d.name()).join(format!("{sp}.parquet"))))
                .collect();
            let sim_dir = r.dir("simulate");
            r.run(s.name, &[s.upstream, &TrackingConfig::section(&c.cfg.window)], &outs, |dir| window_stage(&c.cfg, &sim_dir, dir))
        }),
        Stage::new("train", |c: &Ctx, r: &StageRunner, s: &StageCall| {
            let sets: Vec<String> = c.cfg.run.datasets.iter().flat_map(|d| replica_sets(*d, c.cfg.models.replicas)).collect();
            let mut outs = family_outputs(&r.dir(s.name), sets.iter().map(String::as_str));
            for d in ablation::datasets(&c.cfg) {
                for v in ablation::Variant::all() {
                    let vdir = r.dir(s.name).join(v.set_name(d));
                    outs.extend(v.models().iter().map(|m| crate::engine::models::train::model_path(&vdir.join(m.name()))));
                }
            }
            let win_dir = r.dir("window");
            // Evaluation settings are not part of training: changing them retrains nothing.
            let train_part = (
                &c.cfg.models.unet,
                (&c.cfg.models.train, c.cfg.models.replicas),
                c.cfg.models.sigma,
                c.cfg.models.ddpm_timesteps,
                &c.cfg.models.device,
                c.cfg.models.target,
                c.cfg.models.cfm_prediction,
                (c.cfg.models.pin_detected_start, c.cfg.models.token_motion),
                ablation::datasets(&c.cfg),
            );
            r.run(s.name, &[s.upstream, &TrackingConfig::section(&train_part)], &outs, |dir| {
                train_stage(&c.cfg, &win_dir, dir, c.opts.progress)
            })
        }),
        Stage::new("evaluate", |c: &Ctx, r: &StageRunner, s: &StageCall| {
            let (sim_dir, win_dir, train_dir) = (r.dir("simulate"), r.dir("window"), r.dir("train"));
            let eval_part =
                (&c.cfg.evaluate, c.cfg.models.sampling_steps, c.cfg.models.ddpm_sampling_steps, c.cfg.models.eval_batch, &c.cfg.ablation);
            let dir = r.dir(s.name);
            r.run(
                s.name,
                &[s.upstream, &TrackingConfig::section(&eval_part)],
                &[dir.join("metrics.parquet"), dir.join("metrics.json")],
                |dir| evaluate::run(&c.cfg, &sim_dir, &win_dir, &train_dir, dir),
            )
        }),
        Stage::report(
            |c: &Ctx| c.cfg.run.reports_dir.as_deref(),
            |c, r, s, dir| report::run(&c.cfg, &r.dir("evaluate"), &r.dir("simulate"), s.upstream, dir),
        ),
    ]
}

impl Domain for Tracking {
    fn name(&self) -> &'static str {
        "tracking"
    }
    fn about(&self) -> &'static str {
        "adversarial tracking (Prisoner Escape): predict the evader's next two hours from sparse detections"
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
        let json = ["metrics.json", "curves.json", "steps_study.json", "maps.json"];
        crate::engine::report::union_report(&cfg.run.workdir.clone(), parts, &json, |names, ev, sim, fingerprint, out| {
            cfg.run.datasets = names.iter().map(|n| crate::engine::util::parse_serde_name("dataset", n)).collect::<Result<_>>()?;
            // One part may hold several datasets (a whole run's workdir): report them in the paper's order.
            cfg.run.datasets.sort_by_key(|d| Dataset::ALL.iter().position(|x| x == d));
            report::run(&cfg, ev, sim, fingerprint, out)
        })
    }
}

/// The episodes of one dataset's split, simulated in parallel; those that ran too long are
/// dropped (counted).
pub fn simulate_split(
    terrain: &world::Terrain,
    grid: &sim::PlanGrid,
    detection_factor: f64,
    seeds: [u64; 2],
    max_steps: usize,
    trackers: sim::Trackers,
) -> (Vec<sim::Episode>, u64) {
    let all: Vec<sim::Episode> =
        (seeds[0]..seeds[1]).into_par_iter().map(|s| sim::simulate(terrain, grid, s, detection_factor, trackers)).collect();
    let n = all.len();
    let kept: Vec<sim::Episode> = all.into_iter().filter(|e| e.steps.len() < max_steps).collect();
    let dropped = (n - kept.len()) as u64;
    (kept, dropped)
}

/// Per dataset: detection rate and episode counts, beside the episodes.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SimSummary {
    pub dataset: Dataset,
    /// The factor its detection ranges were simulated with (`simulate.detection_ranges`).
    pub detection_factor: f64,
    pub episodes: u64,
    pub discarded_long: u64,
    pub reached_hideout: u64,
    pub mean_minutes: f64,
    pub detection_rate: f64,
    pub detection_rate_train: f64,
    pub seconds: f64,
}

fn simulate_stage(cfg: &TrackingConfig, dir: &Path) -> Result<StageSummary> {
    let t0 = std::time::Instant::now();
    let mut s = StageSummary::new("simulate");
    let terrain = world::Terrain::load(&cfg.run.terrain)?;
    let grid = sim::PlanGrid::new(&terrain);
    for &d in &cfg.run.datasets {
        let t1 = std::time::Instant::now();
        let mut batches = Vec::new();
        let mut all = Vec::new();
        let mut dropped = 0;
        let mut train_rate = 0.0;
        let factor = cfg.simulate.detection_ranges.factor(d);
        for (split, seeds) in [("train", cfg.simulate.train_seeds), ("val", cfg.simulate.val_seeds), ("test", cfg.simulate.test_seeds)] {
            let (eps, drop) = simulate_split(&terrain, &grid, factor, seeds, cfg.simulate.max_episode_steps, cfg.simulate.trackers);
            dropped += drop;
            if split == "train" {
                train_rate = sim::mean_detection_rate(&eps);
            }
            batches.push(dataset::episodes_batch(d, split, &eps)?);
            all.extend(eps);
        }
        let out = dir.join(d.name());
        std::fs::create_dir_all(&out)?;
        let schema = batches[0].schema();
        crate::engine::parquet::write_parquet_batches_atomic(
            &out.join("episodes.parquet"),
            schema,
            &batches,
            crate::engine::parquet::Codec::Fast,
        )?;
        let summary = SimSummary {
            dataset: d,
            detection_factor: factor,
            episodes: all.len() as u64,
            discarded_long: dropped,
            reached_hideout: all.iter().filter(|e| e.reached_hideout()).count() as u64,
            mean_minutes: all.iter().map(|e| e.steps.len() as f64).sum::<f64>() / all.len().max(1) as f64,
            detection_rate: sim::mean_detection_rate(&all),
            detection_rate_train: train_rate,
            seconds: t1.elapsed().as_secs_f64(),
        };
        crate::engine::util::write_json_atomic(&out.join("summary.json"), &summary)?;
        s.rows_out += all.iter().map(|e| e.steps.len() as u64).sum::<u64>();
        s.add(&format!("{}_episodes", d.name()), summary.episodes);
        s.add(&format!("{}_discarded_long", d.name()), dropped);
        s.add(&format!("{}_detection_rate_pct", d.name()), (summary.detection_rate * 100.0).round() as u64);
    }
    s.seconds = t0.elapsed().as_secs_f64();
    Ok(s)
}

fn window_stage(cfg: &TrackingConfig, sim_dir: &Path, dir: &Path) -> Result<StageSummary> {
    let t0 = std::time::Instant::now();
    let mut s = StageSummary::new("window");
    for &d in &cfg.run.datasets {
        let eps = dataset::read_episodes(&sim_dir.join(d.name()).join("episodes.parquet"), cfg.simulate.detection_ranges.factor(d))?;
        s.rows_in += eps.len() as u64;
        let out = dir.join(d.name());
        std::fs::create_dir_all(&out)?;
        for split in ["train", "val", "test"] {
            let stride = if split == "train" { cfg.window.train_stride } else { cfg.window.eval_stride };
            let w: Vec<dataset::TrackWindow> =
                eps.iter().filter(|(sp, _)| sp == split).flat_map(|(_, e)| dataset::windows_of(e, d, split, stride)).collect();
            s.add(&format!("{}_{split}", d.name()), w.len() as u64);
            s.rows_out += w.len() as u64;
            crate::engine::parquet::write_parquet_atomic(&out.join(format!("{split}.parquet")), &dataset::windows_batch(d, &w)?)?;
        }
    }
    s.seconds = t0.elapsed().as_secs_f64();
    Ok(s)
}

/// Tracking's part of a trained model's card: its dataset and the fitted target transform.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrackingCard {
    pub dataset: Dataset,
    pub target: dataset::FittedTarget,
}

fn train_stage(cfg: &TrackingConfig, win_dir: &Path, dir: &Path, progress: bool) -> Result<StageSummary> {
    let t0 = std::time::Instant::now();
    let mut s = StageSummary::new("train");
    let ablate = ablation::datasets(cfg);
    let main = ablation::Settings::of(&cfg.models);
    let tokens = dataset::token_features(main.token_motion);
    for &d in &cfg.run.datasets {
        let train_w = dataset::read_windows(&win_dir.join(d.name()).join("train.parquet"))?;
        let val_w = dataset::read_windows(&win_dir.join(d.name()).join("val.parquet"))?;
        anyhow::ensure!(
            cfg.models.unet.history_dim == tokens,
            "models.unet.history_dim is {} but a detection token has {tokens} features (3, or 6 with models.token_motion)",
            cfg.models.unet.history_dim,
        );
        let sets = TrainSets { cfg, d, train_w: &train_w, val_w: &val_w, dir, progress };
        crate::engine::models::card::remove_replicas_from(&dir.join(d.name()), cfg.models.replicas)?;
        for (r, name) in replica_sets(d, cfg.models.replicas).iter().enumerate() {
            sets.train(name, main, &Generative::ALL, r, &mut s)?;
        }
        if ablate.contains(&d) {
            for v in ablation::Variant::all() {
                sets.train(&v.set_name(d), v.settings(), &v.models(), 0, &mut s)?;
            }
        }
    }
    s.seconds = t0.elapsed().as_secs_f64();
    Ok(s)
}

/// The train stage's set names of dataset `d`'s main models, one per training (see
/// [`ModelsConfig::replicas`]): `low`, `low/replicas/1`, …
fn replica_sets(d: Dataset, replicas: usize) -> Vec<String> {
    (0..replicas).map(|r| crate::engine::models::card::replica_dir(Path::new(d.name()), r).to_string_lossy().into_owned()).collect()
}

/// One dataset's windows, trained into models of the given settings.
struct TrainSets<'a> {
    cfg: &'a TrackingConfig,
    d: Dataset,
    train_w: &'a [dataset::TrackWindow],
    val_w: &'a [dataset::TrackWindow],
    dir: &'a Path,
    progress: bool,
}

impl TrainSets<'_> {
    /// The `models` families of `settings` into `dir/<name>/<model>` (the network of
    /// `[models.unet]`, its token width the settings'), training `replica` (seed `train.seed + replica`).
    fn train(&self, name: &str, settings: ablation::Settings, models: &[Generative], replica: usize, s: &mut StageSummary) -> Result<()> {
        let mut target =
            dataset::FittedTarget { pin_start: settings.pin_detected_start, ..dataset::FittedTarget::fit(settings.target, self.train_w) };
        if settings.token_motion {
            target = target.with_token_motion(self.train_w);
        }
        let unet = UnetConfig { history_dim: target.token_features(), ..self.cfg.models.unet.clone() };
        let (ts, vs) = (dataset::window_set(self.train_w, &target), dataset::window_set(self.val_w, &target));
        let d = self.d;
        let set = Families {
            name,
            train_set: &ts,
            val_set: &vs,
            unet: &unet,
            train: &TrainConfig { seed: self.cfg.models.train.seed + replica as u64, ..self.cfg.models.train.clone() },
            sigma: self.cfg.models.sigma,
            ddpm_timesteps: self.cfg.models.ddpm_timesteps,
            cfm_prediction: settings.cfm_prediction,
            one_step_share: 0.0,
            horizon: dataset::HORIZON,
            models,
            domain: &|_| TrackingCard { dataset: d, target: target.clone() },
        };
        train_families(&set, self.dir, self.cfg.models.device, self.progress, s)
    }
}

/// `pipeline bench tracking`: simulation speed on this machine.
pub fn bench(terrain: &Path, detection_factor: f64, episodes: u64, trackers: sim::Trackers) -> Result<()> {
    let t0 = std::time::Instant::now();
    let terrain = world::Terrain::load(terrain)?;
    let grid = sim::PlanGrid::new(&terrain);
    let setup = t0.elapsed().as_secs_f64();
    let t1 = std::time::Instant::now();
    let eps: Vec<sim::Episode> =
        (0..episodes).into_par_iter().map(|s| sim::simulate(&terrain, &grid, s, detection_factor, trackers)).collect();
    let secs = t1.elapsed().as_secs_f64();
    let minutes: usize = eps.iter().map(|e| e.steps.len()).sum();
    let rate = sim::mean_detection_rate(&eps);
    println!(
        "bench tracking [detection factor {detection_factor}, {} threads]: terrain + planning grid {setup:.2} s; {episodes} episodes ({minutes} simulated minutes) in {secs:.2} s = {:.1} episodes/s, {:.0} minutes/s; detection rate {:.1} %",
        rayon::current_num_threads(),
        episodes as f64 / secs,
        minutes as f64 / secs,
        rate * 100.0
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn matched_ranges_give_grammis_detection_rates_on_the_train_episodes_and_the_reference_factors_do_not() {
        use super::dataset::DetectionRanges;
        let cfg = super::TrackingConfig::default();
        let terrain = super::world::Terrain::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(&cfg.run.terrain)).unwrap();
        let grid = super::sim::PlanGrid::new(&terrain);
        let (seeds, max, trackers) = (cfg.simulate.train_seeds, cfg.simulate.max_episode_steps, cfg.simulate.trackers);
        let rate = |ranges: DetectionRanges, d: super::Dataset| {
            super::sim::mean_detection_rate(&super::simulate_split(&terrain, &grid, ranges.factor(d), seeds, max, trackers).0)
        };
        assert_eq!(cfg.simulate.detection_ranges, DetectionRanges::Matched, "the default");
        let mut reference_off = 0.0f64;
        for d in super::Dataset::ALL {
            let (ours, grammi) = (rate(DetectionRanges::Matched, d), d.paper_detection_rate());
            assert!((ours - grammi).abs() < 0.03, "{}: {:.1} % against GrAMMI's {:.1} %", d.name(), 100.0 * ours, 100.0 * grammi);
            reference_off = reference_off.max((rate(DetectionRanges::Reference, d) - grammi).abs());
        }
        assert!(reference_off > 0.05, "the reference's factors are more than 5 points off on some dataset: {reference_off:.3}");
    }

    #[test]
    fn the_standard_profile_trains_quicks_network_longer() {
        use crate::engine::models::Profile;
        let (q, st) = (super::ModelsConfig::profile(Profile::Quick), super::ModelsConfig::profile(Profile::Standard));
        assert!(st.train.steps >= 5 * q.train.steps && st.train.patience > 0 && st.unet == q.unet && st.target == q.target);
    }

    #[test]
    fn the_committed_config_lists_the_defaults() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/tracking.toml");
        let file: super::TrackingConfig = toml::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(file, super::TrackingConfig::default(), "{} differs from the code's defaults", path.display());
    }

    /// A committed config under `pipelines/`, read over the code's defaults as a run reads it.
    fn committed(name: &str) -> (std::path::PathBuf, super::TrackingConfig) {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines").join(name);
        let cfg = crate::engine::pipeline::parse_config(&std::fs::read_to_string(&path).unwrap()).unwrap();
        (path, cfg)
    }

    #[test]
    fn the_standard_config_is_the_default_at_the_standard_budget_without_the_ablation() {
        let (path, cfg) = committed("tracking-standard.toml");
        let mut want = super::TrackingConfig::default();
        want.run.workdir = "work/tracking-standard".into();
        want.models = super::ModelsConfig::profile(crate::engine::models::Profile::Standard);
        want.ablation.datasets.clear();
        assert_eq!(cfg, want, "{} is tracking.toml's defaults but for the budget and the ablation", path.display());
    }

    #[test]
    fn the_unseen_config_is_the_default_on_other_test_episodes_without_the_ablation() {
        let (path, cfg) = committed("tracking-unseen.toml");
        let mut want = super::TrackingConfig::default();
        want.run.workdir = "work/tracking-unseen".into();
        want.simulate.test_seeds = [600, 800];
        want.evaluate.eval_windows = 300;
        want.ablation.datasets.clear();
        assert_eq!(cfg, want, "{} is tracking.toml's defaults but for the test episodes, their windows and the ablation", path.display());
        // The trainings are the reference's only while the episodes they learn from are.
        assert_eq!((cfg.simulate.train_seeds, cfg.simulate.val_seeds), (want.simulate.train_seeds, want.simulate.val_seeds));
        let reference = super::TrackingConfig::default().simulate.test_seeds;
        assert!(cfg.simulate.test_seeds[0] >= reference[1], "the unseen episodes must not overlap the reference's test episodes");
    }

    #[test]
    fn the_unseen_standard_config_is_the_standard_one_on_the_unseen_episodes() {
        let (path, cfg) = committed("tracking-unseen-standard.toml");
        let (_, mut want) = committed("tracking-standard.toml");
        let (_, unseen) = committed("tracking-unseen.toml");
        want.run.workdir = "work/tracking-unseen-standard".into();
        want.simulate.test_seeds = unseen.simulate.test_seeds;
        want.evaluate.eval_windows = unseen.evaluate.eval_windows;
        assert_eq!(cfg, want, "{} is tracking-standard.toml but for tracking-unseen.toml's test episodes and windows", path.display());
    }

    #[test]
    fn the_declared_stages_are_the_listed_ones() {
        // `pipeline list` and `--until` read STAGES; the run loop reads the declared list.
        assert_eq!(super::stages().iter().map(|s| s.name).collect::<Vec<_>>(), super::STAGES);
    }
}
