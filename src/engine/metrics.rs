//! Metric rows, the one table every domain's evaluation writes (`metrics.parquet`/`.json`),
//! and the statistics behind them: MAE/RMSE, the ensemble CRPS, quantiles, mean ± std over
//! seeds, and distance errors of K samples for any trajectory type and distance.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use anyhow::Result;
use arrow_array::{ArrayRef, Float64Array, Int64Array, RecordBatch, StringArray, UInt64Array};
use arrow_schema::{DataType, Field};
use serde::{Deserialize, Serialize};

/// A domain's own key columns of a metric row (say which dataset, task or study a row scores),
/// by column name: a text or a whole number each. Empty where a domain needs none.
pub type Keys = BTreeMap<String, serde_json::Value>;

/// One flat metrics row, as written to `metrics.parquet` / `metrics.json`: a domain's key
/// columns, then the columns every domain shares.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct MetricRow {
    /// Flattened: in `metrics.json` the keys stand beside the shared columns.
    #[serde(flatten)]
    pub keys: Keys,
    pub model: String,
    /// Sampling steps of a generative model; 0 for deterministic baselines.
    pub sampling_steps: i64,
    pub seed: u64,
    /// "mean_of_k", "best_of_k" or "ensemble".
    pub aggregate: String,
    pub k: i64,
    /// The domain's metric name ("mae", "crps", "ade", ...).
    pub metric: String,
    /// The domain's feature name.
    pub feature: String,
    pub horizon_min: f64,
    pub value: f64,
}

impl MetricRow {
    /// A text key column's value on this row ("" where the row has no such key).
    pub fn key(&self, name: &str) -> &str {
        self.keys.get(name).and_then(|v| v.as_str()).unwrap_or("")
    }

    /// Keys from (column, value) pairs.
    pub fn keys_of(pairs: &[(&str, serde_json::Value)]) -> Keys {
        pairs.iter().map(|(k, v)| (k.to_string(), v.clone())).collect()
    }
}

/// A domain's key column in the metric table: its name and meaning (field metadata).
pub type KeyColumn = (&'static str, &'static str);

/// The q-quantile (linear between order statistics) of a non-empty sample; 0 when empty. Sorts `v`.
pub fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    quantile_sorted(v, q)
}

/// [`quantile`] of an already sorted sample.
pub fn quantile_sorted(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    interpolate(v, q * (v.len() - 1) as f64)
}

/// The sorted values read at fractional index x (0 ≤ x ≤ len − 1), linear between neighbours.
fn interpolate(v: &[f64], x: f64) -> f64 {
    let (i, f) = (x.floor() as usize, x - x.floor());
    v[i] + (v[(i + 1).min(v.len() - 1)] - v[i]) * f
}

/// The p-quantile of a sorted ensemble of K samples read as a predictive distribution: at
/// plotting position p·(K + 1) (Hyndman–Fan type 6; clamped to the extreme samples), so the
/// band between the (1 − c)/2- and (1 + c)/2-quantiles of a calibrated ensemble holds the truth
/// c of the time (the truth is one more draw: it falls below the i-th of K samples with
/// probability i/(K + 1)). [`quantile_sorted`]'s p·(K − 1) makes the central 80 % band of 10
/// samples cover 65 % for a perfect sampler.
pub fn ensemble_quantile_sorted(v: &[f64], p: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    interpolate(v, (p * (v.len() + 1) as f64 - 1.0).clamp(0.0, (v.len() - 1) as f64))
}

/// The ensemble CRPS of K samples x against the truth y: E|X − y| − ½ E|X − X'| (the sample
/// estimator; equals the absolute error when every sample is the same). Leaves `x` sorted.
pub fn crps(x: &mut [f64], y: f64) -> f64 {
    let k = x.len() as f64;
    x.sort_by(f64::total_cmp);
    let e1 = x.iter().map(|v| (v - y).abs()).sum::<f64>() / k;
    e1 - 0.5 * mean_pair_distance_sorted(x)
}

/// E|X − X'| over all ordered pairs of sorted samples (pairs of a sample with itself included,
/// as the ensemble CRPS counts them): Σ_i Σ_j |x_i − x_j| = 2 Σ_i (2i − k + 1) x_(i), in O(K).
pub fn mean_pair_distance_sorted(x: &[f64]) -> f64 {
    let k = x.len() as f64;
    2.0 * x.iter().enumerate().map(|(i, v)| (2.0 * i as f64 - k + 1.0) * v).sum::<f64>() / (k * k)
}

/// The central bands whose coverage is scored (`coverage_<p>`: the share of true values inside
/// the samples' central p %, between their (100 − p)/2-th and (100 + p)/2-th percentiles): the
/// reliability diagram's points, 50/80/95 among them.
pub const COVERAGE_LEVELS: [u32; 10] = [10, 20, 30, 40, 50, 60, 70, 80, 90, 95];

/// Whether the central `level` % band of a sorted ensemble (read as [`ensemble_quantile_sorted`]
/// does) holds `y`, for each of [`COVERAGE_LEVELS`].
pub fn central_bands_hold(sorted: &[f64], y: f64) -> [bool; COVERAGE_LEVELS.len()] {
    COVERAGE_LEVELS.map(|level| {
        // Exact fractions (80: 0.1 and 0.9), so a band's edges are the same on every machine.
        let (lo, hi) = ((100 - level) as f64 / 200.0, (100 + level) as f64 / 200.0);
        (ensemble_quantile_sorted(sorted, lo)..=ensemble_quantile_sorted(sorted, hi)).contains(&y)
    })
}

pub fn mae(e: &[f64]) -> f64 {
    e.iter().map(|x| x.abs()).sum::<f64>() / e.len() as f64
}

pub fn rmse(e: &[f64]) -> f64 {
    (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt()
}

/// Mean and sample standard deviation (0 for a single value).
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = if v.len() > 1 { v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    (m, var.sqrt())
}

/// Distance errors of K samples per window at the given (future index, horizon label) pairs,
/// for any trajectory type and distance: the mean over samples and windows (`mean_of_k`, the
/// ADE of the trajectory-prediction papers), and the sample with the smallest summed distance over the whole
/// horizon (`best_of_k`), each averaged over windows. Also the mean-of-K error at every step, and
/// the energy score at the horizons (`energy_score`: E‖X − y‖ − ½ E‖X − X′‖, the CRPS of a
/// position: mean of K less half the samples' mean distance to each other, pairs of a sample with
/// itself counted as [`crps`] counts them; a single sample's is its error).
pub fn sample_distance_errors<P>(
    preds: &[Vec<Vec<P>>],
    truths: &[Vec<P>],
    dist: impl Fn(&P, &P) -> f64 + Sync,
    horizons: &[(usize, f64)],
) -> SampleErrors
where
    P: Sync,
{
    use rayon::prelude::*;
    let h = truths.first().map_or(0, |t| t.len());
    let n = truths.len().max(1) as f64;
    let per_window: Vec<(Vec<f64>, Vec<f64>, Vec<f64>)> = preds
        .par_iter()
        .zip(truths)
        .map(|(samples, truth)| {
            let d: Vec<Vec<f64>> = samples.iter().map(|s| s.iter().zip(truth).map(|(p, t)| dist(p, t)).collect()).collect();
            let k = d.len().max(1) as f64;
            let mean: Vec<f64> = (0..h).map(|j| d.iter().map(|row| row[j]).sum::<f64>() / k).collect();
            let best =
                d.iter().min_by(|a, b| a.iter().sum::<f64>().total_cmp(&b.iter().sum::<f64>())).cloned().unwrap_or_else(|| vec![0.0; h]);
            // ½ E‖X − X′‖ over the K² ordered pairs (self-pairs at 0) is the sum over unordered pairs / K².
            let energy = horizons
                .iter()
                .map(|&(j, _)| {
                    let mut pairs = 0.0;
                    for (a, x) in samples.iter().enumerate() {
                        for y in &samples[a + 1..] {
                            pairs += dist(&x[j], &y[j]);
                        }
                    }
                    mean[j] - pairs / (k * k)
                })
                .collect();
            (mean, best, energy)
        })
        .collect();
    let mut per_step = vec![0.0; h];
    let mut best_step = vec![0.0; h];
    let mut energy = vec![0.0; horizons.len()];
    for (m, b, e) in &per_window {
        for j in 0..h {
            per_step[j] += m[j] / n;
            best_step[j] += b[j] / n;
        }
        for (acc, v) in energy.iter_mut().zip(e) {
            *acc += v / n;
        }
    }
    SampleErrors {
        mean_of_k: horizons.iter().map(|&(j, label)| (label, per_step[j])).collect(),
        best_of_k: horizons.iter().map(|&(j, label)| (label, best_step[j])).collect(),
        energy_score: horizons.iter().zip(energy).map(|(&(_, label), v)| (label, v)).collect(),
        per_step,
        window_mean_of_k: per_window.into_iter().map(|(m, _, _)| horizons.iter().map(|&(j, _)| m[j]).collect()).collect(),
    }
}

/// The paired difference of two models' per-window scores `a − b`, averaged first within each
/// group (an episode: its windows share one evader's run, so they are not independent draws),
/// then over groups: (mean, its standard error over groups; 0 with one group). Groups are the
/// distinct values of `group`, in any order.
pub fn paired_by_group(a: &[f64], b: &[f64], group: &[u64]) -> (f64, f64) {
    let mut by: std::collections::BTreeMap<u64, (f64, usize)> = std::collections::BTreeMap::new();
    for ((x, y), g) in a.iter().zip(b).zip(group) {
        let e = by.entry(*g).or_default();
        e.0 += x - y;
        e.1 += 1;
    }
    let d: Vec<f64> = by.values().map(|(s, n)| s / *n as f64).collect();
    let (m, sd) = mean_std(&d);
    (m, if d.len() > 1 { sd / (d.len() as f64).sqrt() } else { 0.0 })
}

/// See [`sample_distance_errors`].
#[derive(Debug, Clone)]
pub struct SampleErrors {
    pub mean_of_k: Vec<(f64, f64)>,
    pub best_of_k: Vec<(f64, f64)>,
    /// (horizon label, energy score averaged over windows).
    pub energy_score: Vec<(f64, f64)>,
    pub per_step: Vec<f64>,
    /// Per window, the mean-of-K error at each of the horizons asked for (for paired comparisons).
    pub window_mean_of_k: Vec<Vec<f64>>,
}

/// The metric table's columns: (column, unit, meaning), kept in `metrics.parquet` as field
/// metadata.
const METRICS_DICTIONARY: &[(&str, &str, &str)] = &[
    ("model", "", "the model scored (a `*_steps_study` model: the same model at other sampling steps)"),
    ("sampling_steps", "", "sampling steps of a generative model; 0 for deterministic baselines"),
    ("seed", "", "evaluation seed (the samples' noise)"),
    ("aggregate", "", "mean_of_k (the mean over K samples), best_of_k (the best sample), ensemble (the K samples as a distribution), episodes (over evaluation episodes, one sample each), ablation_mean_of_k / ablation_change / ablation_change_se (an ablation variant's mean of K, its change against the reference model paired by window and averaged per episode, and that change's standard error over episodes)"),
    ("k", "", "samples drawn per window"),
    ("metric", "", "what is measured (mae, rmse, crps, coverage_80, ade_km, ...); the row's unit column gives its unit"),
    ("feature", "", "the feature it is measured on"),
    ("horizon_min", "min", "the horizon label, minutes ahead of the last history point (0 where a metric has no horizon)"),
    ("value", "", "the metric's value, in the row's unit"),
    ("unit", "", "the unit of value on this row"),
];

/// Metric rows as a flat table: the domain's key columns first (`keys`, in that order; a text
/// or an unsigned whole number, as the first row holds it), then the shared ones, with each
/// row's unit from the domain's `unit_of` and every column's meaning as field metadata.
pub fn metrics_to_batch(rows: &[MetricRow], keys: &[KeyColumn], unit_of: &dyn Fn(&MetricRow) -> &'static str) -> Result<RecordBatch> {
    let mut fields = Vec::new();
    let mut cols: Vec<ArrayRef> = Vec::new();
    for &(name, _) in keys {
        let missing = || anyhow::anyhow!("a metric row lacks the key column `{name}`");
        let values: Vec<&serde_json::Value> = rows.iter().map(|r| r.keys.get(name).ok_or_else(missing)).collect::<Result<_>>()?;
        if values.first().is_some_and(|v| v.is_u64()) {
            let ints = values.iter().map(|v| v.as_u64().ok_or_else(|| anyhow::anyhow!("key `{name}`: {v} is not a whole number")));
            cols.push(Arc::new(UInt64Array::from_iter_values(ints.collect::<Result<Vec<_>>>()?)));
            fields.push(Field::new(name, DataType::UInt64, false));
        } else {
            let texts = values.iter().map(|v| v.as_str().ok_or_else(|| anyhow::anyhow!("key `{name}`: {v} is not a text")));
            cols.push(Arc::new(StringArray::from_iter_values(texts.collect::<Result<Vec<_>>>()?)));
            fields.push(Field::new(name, DataType::Utf8, false));
        }
    }
    fields.extend([
        Field::new("model", DataType::Utf8, false),
        Field::new("sampling_steps", DataType::Int64, false),
        Field::new("seed", DataType::UInt64, false),
        Field::new("aggregate", DataType::Utf8, false),
        Field::new("k", DataType::Int64, false),
        Field::new("metric", DataType::Utf8, false),
        Field::new("feature", DataType::Utf8, false),
        Field::new("horizon_min", DataType::Float64, false),
        Field::new("value", DataType::Float64, false),
        Field::new("unit", DataType::Utf8, false),
    ]);
    let dictionary: Vec<(&str, &str, &str)> = keys.iter().map(|&(k, m)| (k, "", m)).chain(METRICS_DICTIONARY.iter().copied()).collect();
    let schema = super::parquet::documented(fields, &dictionary);
    let s = |f: fn(&MetricRow) -> &str| -> ArrayRef { Arc::new(StringArray::from_iter_values(rows.iter().map(f))) };
    cols.extend([
        s(|r| &r.model),
        Arc::new(Int64Array::from_iter_values(rows.iter().map(|r| r.sampling_steps))),
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.seed))),
        s(|r| &r.aggregate),
        Arc::new(Int64Array::from_iter_values(rows.iter().map(|r| r.k))),
        s(|r| &r.metric),
        s(|r| &r.feature),
        Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.horizon_min))),
        Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.value))),
        Arc::new(StringArray::from_iter_values(rows.iter().map(unit_of))) as ArrayRef,
    ]);
    Ok(RecordBatch::try_new(schema, cols)?)
}

/// Writes an evaluation's metric rows as `metrics.parquet` and `metrics.json` in `out`.
pub fn write_metrics(out: &Path, rows: &[MetricRow], keys: &[KeyColumn], unit_of: &dyn Fn(&MetricRow) -> &'static str) -> Result<()> {
    super::parquet::write_parquet_atomic(&out.join("metrics.parquet"), &metrics_to_batch(rows, keys, unit_of)?)?;
    super::util::write_json_atomic(&out.join("metrics.json"), &rows)
}

/// The evaluate loop every domain feeds: each model at each seed, rows out, in model order
/// then seed order. A deterministic model is scored at the first seed only; its rows stand
/// for the other seeds too (the same numbers, the seed column changed), so that every model
/// has a row per seed in the tables.
pub fn score_models<M>(
    models: &[M],
    seeds: &[u64],
    deterministic: impl Fn(&M) -> bool,
    mut score: impl FnMut(&M, u64) -> Result<Vec<MetricRow>>,
) -> Result<Vec<MetricRow>> {
    let mut rows = Vec::new();
    for m in models {
        let mut once: Option<Vec<MetricRow>> = None;
        for &seed in seeds {
            if let Some(first) = &once {
                rows.extend(first.iter().cloned().map(|r| MetricRow { seed, ..r }));
                continue;
            }
            let r = score(m, seed)?;
            if deterministic(m) {
                once = Some(r.clone());
            }
            rows.extend(r);
        }
    }
    Ok(rows)
}

/// Evenly spaced windows, at most `n` (0 = all): the same subset for every model.
pub fn subset<T: Clone>(v: &[T], n: usize) -> Vec<T> {
    if n == 0 || v.len() <= n {
        return v.to_vec();
    }
    (0..n).map(|i| v[i * v.len() / n].clone()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_paired_difference_averages_within_an_episode_first() {
        // Episode 7 has three windows, episode 9 one: per-episode means 1 and 3, not the pooled 1.5.
        let a = [2.0, 2.0, 2.0, 5.0];
        let b = [1.0, 1.0, 1.0, 2.0];
        let (m, se) = paired_by_group(&a, &b, &[7, 7, 7, 9]);
        assert!((m - 2.0).abs() < 1e-12, "{m}");
        // sd of [1, 3] is √2, over √2 groups: 1.
        assert!((se - 1.0).abs() < 1e-12, "{se}");
        assert_eq!(paired_by_group(&a[..1], &b[..1], &[7]), (1.0, 0.0));
    }

    fn row(keys: &[(&str, serde_json::Value)], model: &str, value: f64) -> MetricRow {
        let (aggregate, metric, feature) = ("mean_of_k".to_string(), "mae".to_string(), "x".to_string());
        MetricRow {
            keys: MetricRow::keys_of(keys),
            model: model.into(),
            sampling_steps: 0,
            seed: 0,
            aggregate,
            k: 1,
            metric,
            feature,
            horizon_min: 0.0,
            value,
        }
    }

    #[test]
    fn a_domains_keys_come_first_typed_and_documented_and_round_trip_through_json() {
        let rows = vec![row(&[("maze", "large".into()), ("episodes", 100.into())], "tcfm", 1.5)];
        let keys: [KeyColumn; 2] = [("maze", "the maze"), ("episodes", "episodes averaged")];
        let b = metrics_to_batch(&rows, &keys, &|_| "m").unwrap();
        let names: Vec<String> = b.schema().fields().iter().map(|f| f.name().clone()).take(3).collect();
        assert_eq!(names, ["maze", "episodes", "model"]);
        assert_eq!(b.schema().field(1).data_type(), &DataType::UInt64);
        assert_eq!(b.schema().field(0).metadata().get("description").map(String::as_str), Some("the maze"));
        let json = serde_json::to_string(&rows).unwrap();
        assert!(json.starts_with("[{\"episodes\":100,\"maze\":\"large\",\"model\""), "{json}");
        assert_eq!(serde_json::from_str::<Vec<MetricRow>>(&json).unwrap(), rows);
        // A row without a declared key is an error naming it, not a silent empty column.
        let bad = vec![row(&[], "tcfm", 1.0)];
        assert!(metrics_to_batch(&bad, &keys, &|_| "m").unwrap_err().to_string().contains("`maze`"));
    }

    #[test]
    fn the_energy_score_of_points_on_a_line_is_their_crps_and_a_single_samples_is_its_error() {
        // One window, two steps, K = 4 samples on a line: the energy score is the CRPS there.
        let samples: Vec<Vec<Vec<f64>>> = vec![vec![vec![0.0, 1.0], vec![2.0, 1.5], vec![3.5, -1.0], vec![1.0, 4.0]]];
        let truth = vec![vec![1.2, 0.5]];
        let e = sample_distance_errors(&samples, &truth, |a: &f64, b: &f64| (a - b).abs(), &[(0, 0.0), (1, 30.0)]);
        for (j, &(label, es)) in e.energy_score.iter().enumerate() {
            let mut x: Vec<f64> = samples[0].iter().map(|s| s[j]).collect();
            let c = crps(&mut x, truth[0][j]);
            assert!((es - c).abs() < 1e-12, "step {j} ({label} min): energy {es} vs CRPS {c}");
            assert!(es < e.mean_of_k[j].1, "a spread ensemble pays less than its mean error");
        }
        let one = sample_distance_errors(&[vec![vec![2.0, 3.0]]], &truth, |a: &f64, b: &f64| (a - b).abs(), &[(0, 0.0), (1, 30.0)]);
        assert_eq!(one.energy_score, vec![(0.0, 0.8), (30.0, 2.5)]);
    }

    #[test]
    fn a_deterministic_model_is_scored_once_and_stands_for_every_seed() {
        let mut calls = Vec::new();
        let rows = score_models(
            &["cv", "gen"],
            &[0, 1, 2],
            |m| *m == "cv",
            |m, seed| {
                calls.push((m.to_string(), seed));
                Ok(vec![MetricRow { seed, ..row(&[], m, seed as f64) }])
            },
        )
        .unwrap();
        assert_eq!(calls.iter().filter(|c| c.0 == "cv").count(), 1);
        assert_eq!(calls.iter().filter(|c| c.0 == "gen").count(), 3);
        let seen: Vec<(String, u64, f64)> = rows.iter().map(|r| (r.model.clone(), r.seed, r.value)).collect();
        let want = [("cv", 0, 0.0), ("cv", 1, 0.0), ("cv", 2, 0.0), ("gen", 0, 0.0), ("gen", 1, 1.0), ("gen", 2, 2.0)];
        assert_eq!(seen, want.map(|(m, s, v)| (m.to_string(), s, v)));
    }
}
