//! Train: `window/train.parquet` (+ val) → `train/{tcfm,ddpm}/{model,ema,optim}.bpk`, `state.json`
//! (step, loss curve, configs). An interrupted training resumes from its last checkpoint.

use std::path::Path;

use anyhow::{Context, Result};

use super::window::{read_windows, turned_copies, WindowMetadata};
use crate::domains::forecast::data::{Augment, Window};
use crate::domains::forecast::models::target::{unet_for, window_set, HeadingFrame, TargetTransform};
use crate::domains::forecast::models::tcfm::{ModelsConfig, TcfmForecaster};
use crate::engine::models::card::{remove_replicas_from, replica_dir, replica_dirs, train_families, Families};
use crate::engine::models::Generative;
use crate::engine::stage::StageSummary;

pub fn metadata(window_dir: &Path) -> Result<WindowMetadata> {
    let p = window_dir.join("metadata.json");
    serde_json::from_str(&std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?)
        .with_context(|| format!("parsing {}", p.display()))
}

pub use crate::domains::forecast::models::tcfm::ForecastCard;

/// A trained forecast model's card (`horizon`: the future steps).
pub type ModelCard = crate::engine::models::card::ModelCard<ForecastCard>;

/// Trains the FlightBERT-style baseline into `fb_dir` (weights, curve, validation); returns the
/// step whose weights it kept.
fn train_flightbert(cfg: &ModelsConfig, train_w: &[Window], val_w: &[Window], step_s: i64, fb_dir: &Path) -> Result<usize> {
    let device = cfg.device.device()?;
    std::fs::create_dir_all(&fb_dir)?;
    let hist: Vec<Vec<[f64; 3]>> = train_w.iter().map(|w| w.history.clone()).collect();
    let fut: Vec<Vec<[f64; 3]>> = train_w.iter().map(|w| w.future.clone()).collect();
    let val_hist: Vec<Vec<[f64; 3]>> = val_w.iter().map(|w| w.history.clone()).collect();
    let val_fut: Vec<Vec<[f64; 3]>> = val_w.iter().map(|w| w.future.clone()).collect();
    let (fb, fit) = crate::domains::forecast::models::flightbert::train_flightbert(
        &cfg.flightbert,
        &hist,
        &fut,
        (&val_hist, &val_fut),
        step_s as f64,
        &device,
    )?;
    let mut store = burn::store::BurnpackStore::from_file(fb_dir.join("model.bpk")).auto_extension(false).overwrite(true);
    use burn::store::ModuleSnapshot;
    fb.net.save_into(&mut store).map_err(|e| anyhow::anyhow!("saving flightbert: {e:?}"))?;
    crate::engine::util::write_json_atomic(&fb_dir.join("curve.json"), &fit.curve)?;
    crate::engine::util::write_json_atomic(&fb_dir.join("validation.json"), &fit.validation)?;
    if let Some(l) = fit.curve.last() {
        let val = fit
            .validation
            .iter()
            .find(|(st, _)| *st == fit.kept_step)
            .map(|(_, v)| format!(", validation ADE {v:.2} km"))
            .unwrap_or_default();
        println!("train: flightbert final loss {l:.4}, kept the weights of step {} of {}{val}", fit.kept_step, fit.curve.len());
    }
    Ok(fit.kept_step)
}

/// A trained U-Net of `train_dir` as a forecaster sampling with `steps` Euler steps, its target,
/// normalisation and spread from its card.
pub fn load_model(train_dir: &Path, model: Generative, models: &ModelsConfig, steps: usize) -> Result<TcfmForecaster> {
    let dir = train_dir.join(model.name());
    let (card, unet) = crate::engine::models::card::load::<ForecastCard>(&dir, models.device, models.eval_batch)?;
    Ok(TcfmForecaster::from_card(unet, card.domain, steps))
}

/// Fits each U-Net model's spread on the validation windows (K samples each at its main
/// sampling steps) and writes the factors into its card.
fn fit_spreads(out_dir: &Path, cfg: &ModelsConfig, val_w: &[Window], k: usize, s: &mut StageSummary) -> Result<()> {
    let val = crate::engine::metrics::subset(val_w, cfg.train.val_windows);
    if val.is_empty() {
        // Nothing to fit on: the samples stay as drawn, and the run says so.
        tracing::warn!("models.spread, models.mean_toward: the val split has no windows, so the samples are left as drawn");
        return Ok(());
    }
    let hist: Vec<Vec<[f64; 3]>> = val.iter().map(|w| w.history.clone()).collect();
    let truth: Vec<Vec<[f64; 3]>> = val.iter().map(|w| w.future.clone()).collect();
    for model in Generative::ALL {
        let f = load_model(out_dir, model, cfg, cfg.sampling_steps_of(model))?;
        // A seed of its own: the evaluation's seeds 0.. must not redraw these samples.
        let mut samples = f.forecast_many(&hist, truth[0].len(), k.max(2), cfg.train.seed ^ 0x5eed_5b1d)?;
        use crate::domains::forecast::models::spread;
        // The mean first (`mean_toward`); the spread is then fitted about the moved samples.
        let mut toward = spread::Calibration::default();
        if cfg.mean_toward == spread::MeanToward::ConstantVelocity {
            toward.toward = fit_mean_toward(&f, model, (&val, val_w), (&samples, &hist, &truth), k, cfg.train.seed, s)?;
            for (ks, h) in samples.iter_mut().zip(&hist) {
                toward.move_mean(ks, h);
            }
        }
        // `spread = "none"` beside a moved mean: the spread as sampled.
        let fitted = cfg.spread != spread::Spread::None;
        // One fit over all windows, or (`altitude_level`) the altitude fitted apart for level
        // histories, whose pooled fit `fit_apart` already makes.
        let level: Option<Vec<bool>> =
            (fitted && cfg.spread_by == spread::SpreadBy::AltitudeLevel).then(|| hist.iter().map(|h| spread::is_level(h)).collect());
        let (pooled, level_fit) = match &level {
            Some(level) => spread::fit_apart(&samples, &truth, level, cfg.spread),
            None if fitted => (spread::fit(&samples, &truth, cfg.spread), (vec![], vec![])),
            None => ((vec![], vec![]), (vec![], vec![])),
        };
        let factors = &pooled.0;
        let path = out_dir.join(model.name()).join("model.json");
        let mut card: ModelCard = crate::engine::util::read_json(&path)?;
        let mean = factors.iter().flatten().sum::<f64>() / (3 * factors.len()).max(1) as f64;
        if fitted {
            println!("train: {} spread fitted on {} validation windows (mean factor {mean:.2})", model.name(), val.len());
        }
        if let Some(level) = &level {
            let n_level = level.iter().filter(|&&l| l).count();
            println!(
                "train: {} spread fitted apart on {n_level} level and {} other validation windows",
                model.name(),
                level.len() - n_level
            );
            s.add(&format!("{}_spread_level_windows", model.name()), n_level as u64);
        }
        card.domain.calibration = spread::Calibration { toward: toward.toward, ..spread::Calibration::new(pooled, level_fit) };
        crate::engine::util::write_json_atomic(&path, &card)?;
        s.add(&format!("{}_spread_windows", model.name()), val.len() as u64);
    }
    Ok(())
}

/// `mean_toward`'s weights per class of history ([`spread::fit_toward_by_class`]), on the
/// spread's validation windows (`val`, with their samples, histories and truths) and every other
/// straight or steady window of `val_all` (a few hundred windows hold two dozen straight ones).
#[allow(clippy::type_complexity)]
fn fit_mean_toward(
    f: &crate::domains::forecast::models::tcfm::TcfmForecaster,
    model: Generative,
    (val, val_all): (&[Window], &[Window]),
    (samples, hist, truth): (&[Vec<Vec<[f64; 3]>>], &[Vec<[f64; 3]>], &[Vec<[f64; 3]>]),
    k: usize,
    seed: u64,
    s: &mut StageSummary,
) -> Result<Vec<Vec<[f64; 3]>>> {
    use crate::domains::forecast::models::spread;
    let picked: std::collections::HashSet<i64> = val.iter().map(|w| w.window_id).collect();
    let extra: Vec<&Window> = val_all
        .iter()
        .filter(|w| !picked.contains(&w.window_id) && spread::steady_class(&w.history) < spread::STEADY_CLASSES.len())
        .collect();
    let mut all_hist = hist.to_vec();
    all_hist.extend(extra.iter().map(|w| w.history.clone()));
    let mut all_truth = truth.to_vec();
    all_truth.extend(extra.iter().map(|w| w.future.clone()));
    // A seed of its own again: the extra windows' draws are not the spread windows'.
    let mut all_samples = samples.to_vec();
    all_samples.extend(f.forecast_many(&all_hist[hist.len()..], truth[0].len(), k.max(2), seed ^ 0x5eed_5b1e)?);
    let toward = spread::fit_toward_by_class(&all_samples, &all_truth, &all_hist);
    let mut n = [0u64; spread::STEADY_CLASSES.len() + 1];
    for h in &all_hist {
        n[spread::steady_class(h)] += 1;
    }
    let first: Vec<String> =
        toward.iter().map(|l| l.first().map_or(String::new(), |v| format!("{:.2} / {:.2} / {:.2}", v[0], v[1], v[2]))).collect();
    println!(
        "train: {} mean toward constant velocity fitted on {} straight, {} steady and {} other validation windows (first step λ lon / lat / alt: {})",
        model.name(),
        n[0],
        n[1],
        n[2],
        first.join(", ")
    );
    s.add(&format!("{}_straight_windows", model.name()), n[0]);
    s.add(&format!("{}_steady_windows", model.name()), n[1]);
    Ok(toward)
}

/// Trains `models.replicas` replicas of every learnt model (see [`replica_dir`]); the summary's
/// counts are replica 0's, with `replicas` beside them.
pub fn run(window_dir: &Path, cfg: &ModelsConfig, k: usize, out_dir: &Path, show_progress: bool) -> Result<StageSummary> {
    let t0 = std::time::Instant::now();
    let mut s = StageSummary::new("train");
    // Left by an earlier `pipeline evaluate` into this workdir: these models are trained here.
    for stale in ["envelope.json", "adopted.json"] {
        let _ = std::fs::remove_file(out_dir.join(stale));
    }
    remove_replicas_from(out_dir, cfg.replicas)?;
    for r in 0..cfg.replicas {
        if cfg.replicas > 1 {
            println!("train: replica {r} of {} (training seed {})", cfg.replicas, cfg.train.seed + r as u64);
        }
        let mut other = StageSummary::new("train");
        train_replica(window_dir, &cfg.replica(r), k, &replica_dir(out_dir, r), show_progress, if r == 0 { &mut s } else { &mut other })?;
    }
    s.add("replicas", cfg.replicas as u64);
    s.seconds = t0.elapsed().as_secs_f64();
    Ok(s)
}

/// One replica: FlightBERT-style, then T-CFM and DDPM side by side, then their spreads.
fn train_replica(window_dir: &Path, cfg: &ModelsConfig, k: usize, out_dir: &Path, show_progress: bool, s: &mut StageSummary) -> Result<()> {
    let meta = metadata(window_dir)?;
    let norm = meta.normalisation.context("no normalisation: the train split is empty, nothing to train on")?;
    let mut train_w = read_windows(&window_dir.join("train.parquet"))?;
    if cfg.augment != Augment::None {
        let speed_max = if cfg.augment == Augment::RotationsAndSpeeds { cfg.augment_speed_max } else { 1.0 };
        let turned = turned_copies(&train_w, cfg.augment_copies, cfg.train.seed, speed_max);
        s.add("turned_copies", turned.len() as u64);
        train_w.extend(turned);
    }
    let val_w = read_windows(&window_dir.join("val.parquet"))?;
    let heading = HeadingFrame::of_config(cfg.frame, &norm, meta.step_s as f64, &train_w);
    let target = TargetTransform::built(cfg.target, cfg.kinematic_anchor_steps, heading, &train_w, &norm)
        .with_altitude_knee(cfg.altitude_knee_ft / crate::domains::forecast::metrics::FT_PER_M, &train_w, &norm)
        .with_history(cfg.history, &train_w, &norm)
        .with_clock(cfg.clock);
    let (ts, vs) = (window_set(&train_w, &norm, &target), window_set(&val_w, &norm, &target));
    let unet = unet_for(&cfg.unet, &target);
    // The FlightBERT-style baseline learns from the raw windows (its own binary encoding).
    let kept = train_flightbert(cfg, &train_w, &val_w, meta.step_s, &out_dir.join("flightbert"))?;
    s.add("flightbert_steps", kept as u64);
    for model in Generative::ALL {
        let dir = out_dir.join(model.name());
        std::fs::create_dir_all(&dir)?;
        crate::engine::util::write_json_atomic(&dir.join("target.json"), &target)?;
    }
    let card = |model: Generative| ForecastCard {
        normalisation: norm.clone(),
        target: target.clone(),
        sampling_steps: cfg.sampling_steps_of(model),
        history: meta.history,
        step_s: meta.step_s,
        calibration: Default::default(),
    };
    let set = Families {
        name: "",
        train_set: &ts,
        val_set: &vs,
        unet: &unet,
        train: &cfg.train,
        sigma: cfg.sigma,
        ddpm_timesteps: cfg.ddpm_timesteps,
        cfm_prediction: cfg.cfm_prediction,
        one_step_share: 0.0,
        horizon: meta.future,
        models: &crate::engine::models::Generative::ALL,
        domain: &card,
    };
    train_families(&set, out_dir, cfg.device, show_progress, s)?;
    if cfg.spread != crate::domains::forecast::models::spread::Spread::None
        || cfg.mean_toward != crate::domains::forecast::models::spread::MeanToward::None
    {
        fit_spreads(out_dir, cfg, &val_w, k, s)?;
    }
    Ok(())
}

/// Where a trained forecast run keeps what `adopt` takes: `<workdir>/train` (the models) and
/// `<workdir>/window` (the windows they were trained on). `dir` may be the workdir or its train/.
pub fn trained_run(dir: &Path) -> Result<(std::path::PathBuf, std::path::PathBuf)> {
    let train = if dir.join("tcfm").is_dir() { dir.to_path_buf() } else { dir.join("train") };
    let window = train.parent().map(|p| p.join("window")).unwrap_or_default();
    for need in
        [train.join("tcfm/model.json"), train.join("ddpm/model.json"), train.join("flightbert/model.bpk"), window.join("train.parquet")]
    {
        anyhow::ensure!(
            need.is_file(),
            "{}: not a trained forecast run (no {}); pass the workdir of a `pipeline run forecast` that got past its train stage",
            dir.display(),
            need.display()
        );
    }
    Ok((train, window))
}

/// The files whose content decides an adopted model's scores: weights, cards, target, and the
/// windows the envelope is fitted on (what the adopt stage's fingerprint hashes).
pub fn trained_files(train: &Path, window: &Path) -> Vec<std::path::PathBuf> {
    let mut v = Vec::new();
    for replica in replica_dirs(train) {
        for model in Generative::ALL {
            let d = replica.join(model.name());
            v.extend([crate::engine::models::train::model_path(&d), d.join("model.json"), d.join("target.json")]);
        }
        v.push(replica.join("flightbert/model.bpk"));
    }
    v.push(window.join("train.parquet"));
    v
}

/// What `pipeline evaluate` records about the models it scored.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Adopted {
    pub source: std::path::PathBuf,
    /// The raw store the models were trained on.
    pub source_store_fingerprint: String,
    /// Optimiser steps each U-Net model was trained for (its loss curve's last step).
    pub steps: std::collections::BTreeMap<String, usize>,
}

/// Instead of training: checks that the models of a trained run (`source`, see [`trained_run`])
/// fit this run's windows and config, and copies them into `out_dir` with the envelope of
/// their training flights (`envelope.json`, for the plausibility check) and `adopted.json`.
pub fn adopt(source: &Path, cfg: &crate::domains::forecast::config::ForecastConfig, out_dir: &Path) -> Result<StageSummary> {
    let t0 = std::time::Instant::now();
    let mut s = StageSummary::new("train");
    let (train, window) = check_adoptable(source, cfg)?;
    let mut steps = std::collections::BTreeMap::new();
    for model in Generative::ALL {
        let curve: Vec<crate::engine::models::train::LossPoint> =
            crate::engine::util::read_json_if_present(&train.join(model.name()).join("curve.json"))?.unwrap_or_default();
        steps.insert(model.name().to_string(), curve.last().map_or(0, |p| p.step));
    }
    let replicas = replica_dirs(&train);
    remove_replicas_from(out_dir, replicas.len())?;
    for (r, replica) in replicas.iter().enumerate() {
        for sub in Generative::ALL.iter().map(|m| m.name()).chain(["flightbert"]) {
            copy_files(&replica.join(sub), &replica_dir(out_dir, r).join(sub), &mut s)?;
        }
    }
    s.add("replicas", replicas.len() as u64);
    let trained = read_windows(&window.join("train.parquet"))?;
    let envelope = crate::domains::forecast::metrics::training_envelope(&trained, cfg.resample.step_s);
    crate::engine::util::write_json_atomic(&out_dir.join("envelope.json"), &envelope)?;
    let source_store_fingerprint = metadata(&window).map(|m| m.store_fingerprint).unwrap_or_default();
    crate::engine::util::write_json_atomic(
        &out_dir.join("adopted.json"),
        &Adopted { source: source.to_path_buf(), source_store_fingerprint, steps },
    )?;
    s.rows_in = trained.len() as u64;
    s.seconds = t0.elapsed().as_secs_f64();
    Ok(s)
}

/// Copies the files of folder `from` (not its subfolders) into `to`, each atomically.
fn copy_files(from: &Path, to: &Path, s: &mut StageSummary) -> Result<()> {
    std::fs::create_dir_all(to)?;
    for e in std::fs::read_dir(from).with_context(|| format!("reading {}", from.display()))? {
        let e = e?;
        if e.file_type()?.is_file() {
            crate::engine::util::copy_atomic(&e.path(), &to.join(e.file_name()))?;
            s.add("files_copied", 1);
        }
    }
    Ok(())
}

/// Before any stage runs: `source` is a trained run (see [`trained_run`]) whose models fit this
/// config (window shape, grid, U-Net, DDPM steps), and this run's workdir is not its own (the
/// ETL would overwrite the windows the models were trained on).
pub fn check_adoptable(
    source: &Path,
    cfg: &crate::domains::forecast::config::ForecastConfig,
) -> Result<(std::path::PathBuf, std::path::PathBuf)> {
    let (train, window) = trained_run(source)?;
    if let (Some(Ok(theirs)), Ok(ours)) = (train.parent().map(|p| p.canonicalize()), cfg.run.workdir.canonicalize()) {
        anyhow::ensure!(theirs != ours, "{}: the models' own workdir; evaluate into another --workdir", cfg.run.workdir.display());
    }
    for model in Generative::ALL {
        let card_path = train.join(model.name()).join("model.json");
        let card: ModelCard = crate::engine::util::read_json(&card_path)?;
        let want = [
            ("window.history", card.domain.history.to_string(), cfg.window.history.to_string()),
            ("window.future", card.horizon.to_string(), cfg.window.future.to_string()),
            ("resample.step_s", card.domain.step_s.to_string(), cfg.resample.step_s.to_string()),
            ("models.unet", format!("{:?}", card.unet), format!("{:?}", unet_for(&cfg.models.unet, &card.domain.target))),
            ("models.ddpm_timesteps", card.ddpm_timesteps.to_string(), cfg.models.ddpm_timesteps.to_string()),
            (
                "models.cfm_prediction",
                crate::engine::util::serde_name(&card.cfm_prediction),
                crate::engine::util::serde_name(&cfg.models.cfm_prediction),
            ),
        ];
        for (key, theirs, ours) in want {
            anyhow::ensure!(
                theirs == ours,
                "{}: the model was trained with {key} = {theirs}, this config has {ours}; pass the config it was trained with (--config)",
                card_path.display()
            );
        }
    }
    Ok((train, window))
}
