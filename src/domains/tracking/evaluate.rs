//! Evaluate: every model on the same test windows of each dataset, all seeds → flat metric rows
//! (`dataset`, `model`, `sampling_steps`, `seed`, `aggregate`, `k`, metric `ade`, feature `pos`,
//! `horizon_min`; aggregate `sample_mean`, the ADE of the samples' mean; and, aggregate
//! `ensemble`, the energy score and the central bands' coverage per axis), the sampling-steps
//! study with time per window, and a few windows for the maps.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Result;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::ablation;
use super::baselines::{constant_velocity, particle_filter};
use super::dataset::{self, denormalise, Dataset, TrackWindow, HORIZON};
use super::{TrackingCard, TrackingConfig};
use crate::engine::metrics::{central_bands_hold, sample_distance_errors, score_models, KeyColumn, MetricRow, COVERAGE_LEVELS};
use crate::engine::models::cfm::Pin;
use crate::engine::models::{Generative, TrainedUnet};
use crate::engine::stage::StageSummary;

/// Reported horizons: future indices 0, 29, 59, 89, 119 as 0/30/60/90/120 min (the reference's).
pub const HORIZONS: [(usize, f64); 5] = [(0, 0.0), (29, 30.0), (59, 60.0), (89, 90.0), (119, 120.0)];

/// The key column of tracking's metric rows.
pub const KEYS: [KeyColumn; 1] = [("dataset", "the simulated dataset (how often the evader is detected): low, medium or high")];

/// Distance as a fraction of the map side (the papers' unit).
fn map_distance(a: &[f64; 2], b: &[f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt() / super::world::SIZE as f64
}

/// A trained U-Net of one dataset, ready to sample (fused CPU path on flex): each of its
/// trainings (`models.replicas`) with its target; seed `s` samples training `s mod n`.
pub struct UnetTracker {
    /// Its rows' model name (the family's, or an ablation variant's).
    pub name: String,
    trainings: Vec<(TrainedUnet, dataset::FittedTarget)>,
}

impl UnetTracker {
    pub fn load(cfg: &TrackingConfig, train_dir: &Path, d: Dataset, model: Generative) -> Result<Self> {
        Self::load_from(cfg, &train_dir.join(d.name()), model, model.name().into())
    }

    /// The `model` family trained under `dir` (a dataset's folder, or an ablation variant's),
    /// every training of it that `dir` holds.
    pub fn load_from(cfg: &TrackingConfig, dir: &Path, model: Generative, name: String) -> Result<Self> {
        let trainings = crate::engine::models::card::replica_dirs(dir)
            .iter()
            .map(|r| {
                let (card, unet) =
                    crate::engine::models::card::load::<TrackingCard>(&r.join(model.name()), cfg.models.device, cfg.models.eval_batch)?;
                Ok((unet, card.domain.target))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { name, trainings })
    }

    /// K samples per window in map cells, from training `seed mod n`.
    pub fn predict(&self, windows: &[TrackWindow], k: usize, steps: usize, seed: u64) -> Result<Vec<Vec<Vec<[f64; 2]>>>> {
        let (unet, target) = &self.trainings[(seed % self.trainings.len() as u64) as usize];
        let device = &unet.device;
        let mut out = Vec::with_capacity(windows.len());
        for (c, chunk) in windows.chunks(unet.batch).enumerate() {
            let ws = dataset::window_set(chunk, target);
            let idx: Vec<usize> = (0..chunk.len()).collect();
            let (cond, _, mask) = ws.batch(&idx, device);
            // The pinned values come from the detections, never from the truth in `ws.future`.
            let pin = mask.map(|mask| Pin {
                mask,
                values: crate::engine::models::noise::tensor3(target.pin_values(chunk), [chunk.len(), HORIZON, 2], device),
            });
            let v = unet.sample(&cond, chunk.len(), HORIZON, k, steps, seed, c, pin.as_ref())?;
            for (w, win) in chunk.iter().enumerate() {
                let back = |j: usize, a: usize, y: f32| denormalise(target.inverse(win, j, a, y) as f64);
                out.push(
                    (0..k)
                        .map(|s| {
                            let base = (w * k + s) * HORIZON * 2;
                            (0..HORIZON).map(|j| [back(j, 0, v[base + 2 * j]), back(j, 1, v[base + 2 * j + 1])]).collect()
                        })
                        .collect(),
                );
            }
        }
        Ok(out)
    }
}

/// What a model is in the evaluation loop.
enum Model {
    ConstantVelocity,
    ParticleFilter,
    Unet(Box<UnetTracker>, usize),
}

impl Model {
    fn name(&self) -> String {
        match self {
            Model::ConstantVelocity => "constant_velocity".into(),
            Model::ParticleFilter => "particle_filter".into(),
            Model::Unet(u, _) => u.name.clone(),
        }
    }
    fn steps(&self) -> i64 {
        match self {
            Model::Unet(_, n) => *n as i64,
            _ => 0,
        }
    }
    fn predict(&self, cfg: &TrackingConfig, w: &[TrackWindow], k: usize, seed: u64) -> Result<Vec<Vec<Vec<[f64; 2]>>>> {
        Ok(match self {
            Model::ConstantVelocity => w.iter().map(|w| vec![constant_velocity(w)]).collect(),
            Model::ParticleFilter => w
                .par_iter()
                .enumerate()
                .map(|(i, w)| particle_filter(w, k, &cfg.evaluate.particle_filter, seed * 1_000_003 + i as u64))
                .collect(),
            Model::Unet(u, n) => u.predict(w, k, *n, seed)?,
        })
    }
}

/// Per-step mean-of-K error of one model (seed 0), for the chart.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Curve {
    pub dataset: Dataset,
    pub model: String,
    pub per_step: Vec<f64>,
}

/// Time per window of a generative model at N sampling steps.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Timing {
    pub dataset: Dataset,
    pub model: String,
    pub sampling_steps: usize,
    pub windows: usize,
    pub k: usize,
    pub seconds_per_window: f64,
}

/// A test window with every model's first samples, for the maps.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MapWindow {
    pub dataset: Dataset,
    pub window_id: String,
    pub detections: Vec<[f64; 2]>,
    pub truth: Vec<[f64; 2]>,
    pub known_hideout: [f64; 2],
    pub samples: BTreeMap<String, Vec<Vec<[f64; 2]>>>,
}

/// The metric of the simulated world's row (model `simulator`): the share of an episode's
/// minutes in which a camera, the helicopter or a search party saw the fugitive, averaged over
/// the dataset's episodes (GrAMMI's datasets: 12.9 / 44.0 / 63.1 %).
pub const DETECTION_RATE: &str = "detection_rate";

/// The `detection_rate` row of dataset `d` from the simulate stage's summary (none when a
/// workdir has no summary, as an evaluation of adopted models may not).
fn detection_rate_row(d: Dataset, sim_dir: &Path) -> Result<Option<MetricRow>> {
    let summary: Option<super::SimSummary> = crate::engine::util::read_json_if_present(&sim_dir.join(d.name()).join("summary.json"))?;
    Ok(summary.map(|sim| MetricRow {
        keys: MetricRow::keys_of(&[("dataset", d.name().into())]),
        model: "simulator".into(),
        sampling_steps: 0,
        seed: 0,
        aggregate: "episodes".into(),
        k: 0,
        metric: DETECTION_RATE.into(),
        feature: "detected".into(),
        horizon_min: 0.0,
        value: sim.detection_rate,
    }))
}

#[allow(clippy::too_many_arguments)]
fn rows_of(
    d: Dataset,
    model: &str,
    steps: i64,
    seed: u64,
    k: usize,
    preds: &[Vec<Vec<[f64; 2]>>],
    truths: &[Vec<[f64; 2]>],
) -> (Vec<MetricRow>, Vec<f64>) {
    let e = sample_distance_errors(preds, truths, map_distance, &HORIZONS);
    let k_eff = preds.first().map_or(k, |p| p.len()) as i64;
    let row = |aggregate: &str, h: f64, v: f64| MetricRow {
        keys: MetricRow::keys_of(&[("dataset", d.name().into())]),
        model: model.into(),
        sampling_steps: steps,
        seed,
        aggregate: aggregate.into(),
        k: k_eff,
        metric: "ade".into(),
        feature: "pos".into(),
        horizon_min: h,
        value: v,
    };
    let mut rows: Vec<MetricRow> = e.mean_of_k.iter().map(|&(h, v)| row("mean_of_k", h, v)).collect();
    rows.extend(e.best_of_k.iter().map(|&(h, v)| row("best_of_k", h, v)));
    // The K samples' mean as one point forecast: what a sampler knows beyond its spread (mean of
    // K charges a calibrated sampler its spread, up to √2 × a point forecast's error where the
    // motion cannot be told from the detections). A single forecast's equals its mean of K.
    let means: Vec<Vec<Vec<[f64; 2]>>> = preds.iter().map(|samples| vec![sample_mean(samples)]).collect();
    let of_mean = sample_distance_errors(&means, truths, map_distance, &HORIZONS);
    rows.extend(of_mean.mean_of_k.iter().map(|&(h, v)| row(SAMPLE_MEAN, h, v)));
    // The samples as a distribution (the guide's CRPS and bands beside the paper's mean of K).
    let ensemble = |metric: &str, feature: &str, h: f64, v: f64| MetricRow {
        aggregate: "ensemble".into(),
        metric: metric.into(),
        feature: feature.into(),
        ..row("", h, v)
    };
    rows.extend(e.energy_score.iter().map(|&(h, v)| ensemble(ENERGY_SCORE, "pos", h, v)));
    if k_eff > 1 {
        rows.extend(band_coverage(preds, truths).into_iter().map(|(level, axis, h, v)| ensemble(&format!("coverage_{level}"), axis, h, v)));
    }
    (rows, e.per_step)
}

/// The energy score's metric name (`ensemble` rows, feature `pos`, fraction of the map side).
pub const ENERGY_SCORE: &str = "energy_score";

/// The aggregate of the `ade` rows scoring the mean of the K samples as one forecast.
pub const SAMPLE_MEAN: &str = "sample_mean";

/// The per-step mean position of a window's samples.
fn sample_mean(samples: &[Vec<[f64; 2]>]) -> Vec<[f64; 2]> {
    let k = samples.len().max(1) as f64;
    let steps = samples.first().map_or(0, |s| s.len());
    (0..steps).map(|j| [0, 1].map(|a| samples.iter().map(|s| s[j][a]).sum::<f64>() / k)).collect()
}

/// The share of windows whose truth lies inside the samples' central band, per level of
/// [`COVERAGE_LEVELS`], axis (`x`, `y`) and reported horizon: (level, axis, horizon, share).
fn band_coverage(preds: &[Vec<Vec<[f64; 2]>>], truths: &[Vec<[f64; 2]>]) -> Vec<(u32, &'static str, f64, f64)> {
    let mut out = Vec::new();
    let n = truths.len().max(1) as f64;
    for &(j, h) in &HORIZONS {
        for (a, axis) in ["x", "y"].into_iter().enumerate() {
            let mut held = [0usize; COVERAGE_LEVELS.len()];
            let mut x = Vec::new();
            for (samples, truth) in preds.iter().zip(truths) {
                x.clear();
                x.extend(samples.iter().map(|s| s[j][a]));
                x.sort_by(f64::total_cmp);
                for (c, hold) in held.iter_mut().zip(central_bands_hold(&x, truth[j][a])) {
                    *c += hold as usize;
                }
            }
            out.extend(COVERAGE_LEVELS.iter().zip(held).map(|(&level, c)| (level, axis, h, c as f64 / n)));
        }
    }
    out
}

/// The sampling-steps study (seed 0): accuracy and time per window at each N, for the U-Nets.
fn steps_study(
    cfg: &TrackingConfig,
    d: Dataset,
    test: &[TrackWindow],
    models: &[Model],
    rows: &mut Vec<MetricRow>,
    timings: &mut Vec<Timing>,
) -> Result<()> {
    let k = cfg.evaluate.k;
    // The sampling-steps study (seed 0): accuracy and time per window at each N.
    let study = crate::engine::metrics::subset(test, cfg.evaluate.steps_study_windows);
    let study_truths: Vec<Vec<[f64; 2]>> = study.iter().map(|w| w.truth()).collect();
    let study_k = if cfg.evaluate.steps_study_k == 0 { k } else { cfg.evaluate.steps_study_k };
    for m in models {
        let Model::Unet(u, _) = m else { continue };
        for &n in &cfg.evaluate.steps_study {
            let t1 = std::time::Instant::now();
            let preds = u.predict(&study, study_k, n, 0)?;
            let secs = t1.elapsed().as_secs_f64();
            let (r, _) = rows_of(d, &format!("{}_steps_study", u.name), n as i64, 0, study_k, &preds, &study_truths);
            rows.extend(r);
            timings.push(Timing {
                dataset: d,
                model: u.name.clone(),
                sampling_steps: n,
                windows: study.len(),
                k: study_k,
                seconds_per_window: secs / study.len().max(1) as f64,
            });
        }
    }
    Ok(())
}

/// The ablation table's rows (evaluation seed 0, `[ablation]`'s K, each of its step counts, the
/// main table's windows): per family, the reference, each one-departure variant and our model
/// (every departure; `main`'s U-Nets): `ablation_mean_of_k` ADE, and the change against the
/// reference paired by window and averaged per episode first (`ablation_change`, with
/// `ablation_change_se` its standard error over episodes).
fn ablation_rows(
    cfg: &TrackingConfig,
    d: Dataset,
    test: &[TrackWindow],
    truths: &[Vec<[f64; 2]>],
    train_dir: &Path,
    main: &[Model],
) -> Result<Vec<MetricRow>> {
    let k = cfg.ablation.k;
    let episodes: Vec<u64> = test.iter().map(|w| w.seed).collect();
    let mut rows = Vec::new();
    // The main table's U-Nets (ours, the published models) are scored here too, not loaded again.
    let scored = |name: &str| {
        main.iter().find_map(|x| match x {
            Model::Unet(u, _) if u.name == name => Some(&**u),
            _ => None,
        })
    };
    for m in Generative::ALL {
        let variants: Vec<ablation::Variant> = ablation::Variant::all().filter(|v| v.models().contains(&m)).collect();
        let mut loaded = Vec::new();
        for v in variants.iter().filter(|v| scored(&v.model_name(m)).is_none()) {
            loaded.push(UnetTracker::load_from(cfg, &train_dir.join(v.set_name(d)), m, v.model_name(m))?);
        }
        // The published model first (the reference of every change), then each variant, then ours.
        let names = variants.iter().map(|v| v.model_name(m)).chain(std::iter::once(m.name().to_string()));
        let trackers: Vec<&UnetTracker> = names.filter_map(|n| scored(&n).or_else(|| loaded.iter().find(|u| u.name == n))).collect();
        for &n in &cfg.ablation.steps {
            let mut reference: Option<Vec<Vec<f64>>> = None;
            for u in &trackers {
                let preds = u.predict(test, k, n, 0)?;
                let e = sample_distance_errors(&preds, truths, map_distance, &HORIZONS);
                let row = |aggregate: &str, h: f64, value: f64| MetricRow {
                    keys: MetricRow::keys_of(&[("dataset", d.name().into())]),
                    model: u.name.clone(),
                    sampling_steps: n as i64,
                    seed: 0,
                    aggregate: aggregate.into(),
                    k: k as i64,
                    metric: "ade".into(),
                    feature: "pos".into(),
                    horizon_min: h,
                    value,
                };
                rows.extend(e.mean_of_k.iter().map(|&(h, v)| row("ablation_mean_of_k", h, v)));
                match &reference {
                    None => reference = Some(e.window_mean_of_k),
                    Some(r) => {
                        for (i, &(_, h)) in HORIZONS.iter().enumerate() {
                            let a: Vec<f64> = e.window_mean_of_k.iter().map(|w| w[i]).collect();
                            let b: Vec<f64> = r.iter().map(|w| w[i]).collect();
                            let (change, se) = crate::engine::metrics::paired_by_group(&a, &b, &episodes);
                            rows.push(row("ablation_change", h, change));
                            rows.push(row("ablation_change_se", h, se));
                        }
                    }
                }
            }
        }
    }
    Ok(rows)
}

/// The windows drawn on maps, their samples filled in as the models are scored.
fn map_windows(d: Dataset, test: &[TrackWindow], truths: &[Vec<[f64; 2]>], map_idx: &[usize]) -> Vec<MapWindow> {
    map_idx
        .iter()
        .map(|&i| {
            let w = &test[i];
            MapWindow {
                dataset: d,
                window_id: w.window_id.clone(),
                detections: w.detections.iter().map(|p| [denormalise(p[1] as f64), denormalise(p[2] as f64)]).collect(),
                truth: truths[i].clone(),
                known_hideout: w.known_hideout(),
                samples: BTreeMap::new(),
            }
        })
        .collect()
}

/// The unit of a tracking metric row's value.
fn unit(r: &MetricRow) -> &'static str {
    if r.metric == DETECTION_RATE || r.metric.starts_with("coverage_") {
        "share"
    } else {
        "map_side"
    }
}

pub fn run(cfg: &TrackingConfig, sim_dir: &Path, win_dir: &Path, train_dir: &Path, out: &Path) -> Result<StageSummary> {
    let t0 = std::time::Instant::now();
    let mut s = StageSummary::new("evaluate");
    let (mut rows, mut curves, mut timings, mut maps) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let k = cfg.evaluate.k;
    for &d in &cfg.run.datasets {
        let test = crate::engine::metrics::subset(
            &dataset::read_windows(&win_dir.join(d.name()).join(cfg.evaluate.split.file()))?,
            cfg.evaluate.eval_windows,
        );
        anyhow::ensure!(!test.is_empty(), "{}: no {} windows", d.name(), cfg.evaluate.split.file());
        s.rows_in += test.len() as u64;
        let truths: Vec<Vec<[f64; 2]>> = test.iter().map(|w| w.truth()).collect();
        let mut models = vec![Model::ConstantVelocity, Model::ParticleFilter];
        for m in Generative::ALL {
            models.push(Model::Unet(Box::new(UnetTracker::load(cfg, train_dir, d, m)?), cfg.models.sampling_steps_of(m)));
        }
        let ablate = ablation::datasets(cfg).contains(&d);
        if ablate {
            // The published baselines beside ours, at the same steps, windows, K and seeds.
            let v = ablation::Variant(None);
            for m in Generative::ALL {
                let u = UnetTracker::load_from(cfg, &train_dir.join(v.set_name(d)), m, v.model_name(m))?;
                models.push(Model::Unet(Box::new(u), cfg.models.sampling_steps_of(m)));
            }
        }
        let map_idx: Vec<usize> = (0..cfg.evaluate.map_windows.min(test.len()))
            .map(|i| (2 * i + 1) * test.len() / (2 * cfg.evaluate.map_windows.max(1)))
            .collect();
        let mut dmaps = map_windows(d, &test, &truths, &map_idx);
        let seeds: Vec<u64> = (0..cfg.evaluate.seeds).collect();
        let deterministic = |m: &Model| matches!(m, Model::ConstantVelocity);
        rows.extend(score_models(&models, &seeds, deterministic, |m, seed| {
            let preds = m.predict(cfg, &test, k, seed)?;
            let (r, per_step) = rows_of(d, &m.name(), m.steps(), seed, k, &preds, &truths);
            if seed == 0 {
                curves.push(Curve { dataset: d, model: m.name(), per_step });
                for (mw, &i) in dmaps.iter_mut().zip(&map_idx) {
                    mw.samples.insert(m.name(), preds[i].iter().take(10).cloned().collect());
                }
            }
            Ok(r)
        })?);
        s.add("models", models.len() as u64);
        steps_study(cfg, d, &test, &models, &mut rows, &mut timings)?;
        if ablate {
            rows.extend(ablation_rows(cfg, d, &test, &truths, train_dir, &models)?);
        }
        rows.extend(detection_rate_row(d, sim_dir)?);
        maps.extend(dmaps);
        println!("evaluate: {} done ({} test windows) after {:.0} s", d.name(), test.len(), t0.elapsed().as_secs_f64());
    }
    s.rows_out = rows.len() as u64;
    crate::engine::util::write_json_atomic(&out.join("curves.json"), &curves)?;
    crate::engine::util::write_json_atomic(&out.join("steps_study.json"), &timings)?;
    crate::engine::util::write_json_atomic(&out.join("maps.json"), &maps)?;
    crate::engine::metrics::write_metrics(out, &rows, &KEYS, &unit)?;
    s.seconds = t0.elapsed().as_secs_f64();
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ade(rows: &[MetricRow], agg: &str) -> Vec<f64> {
        rows.iter().filter(|r| r.aggregate == agg && r.metric == "ade").map(|r| r.value).collect()
    }

    #[test]
    fn the_samples_mean_is_scored_as_one_forecast() {
        let side = super::super::world::SIZE as f64;
        let truths = vec![vec![[100.0, 100.0]; HORIZON]];
        // Two samples either side of the truth: each 30 cells off, their mean on it.
        let spread = vec![vec![vec![[130.0, 100.0]; HORIZON], vec![[70.0, 100.0]; HORIZON]]];
        let (rows, _) = rows_of(Dataset::High, "m", 1, 0, 2, &spread, &truths);
        let at = |agg: &str| ade(&rows, agg);
        assert_eq!(at(SAMPLE_MEAN).len(), HORIZONS.len(), "a row per horizon");
        assert!(at(SAMPLE_MEAN).iter().all(|v| v.abs() < 1e-12), "{:?}", at(SAMPLE_MEAN));
        assert!(at("mean_of_k").iter().all(|v| (v - 30.0 / side).abs() < 1e-12), "{:?}", at("mean_of_k"));
        // One forecast: its mean is itself.
        let one = vec![vec![vec![[110.0, 100.0]; HORIZON]]];
        let (rows, _) = rows_of(Dataset::High, "m", 1, 0, 1, &one, &truths);
        let at = |agg: &str| ade(&rows, agg);
        assert_eq!(at(SAMPLE_MEAN), at("mean_of_k"));
        assert!((at(SAMPLE_MEAN)[0] - 10.0 / side).abs() < 1e-12);
    }
}
