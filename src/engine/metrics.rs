//! Metric rows, the one table every domain's evaluation writes (`metrics.parquet`/`.json`),
//! and the statistics behind them: MAE/RMSE, the ensemble CRPS, quantiles, mean ± std over
//! seeds, and distance errors of K samples for any trajectory type and distance.

use std::sync::Arc;

use arrow_array::{ArrayRef, Float64Array, Int64Array, RecordBatch, StringArray, UInt64Array};
use arrow_schema::{DataType, Field};
use serde::{Deserialize, Serialize};

/// One flat metrics row, as written to `metrics.parquet` / `metrics.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct MetricRow {
    /// The dataset of a domain that has several; absent where a domain has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dataset: Option<String>,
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
    let x = q * (v.len() - 1) as f64;
    let (i, f) = (x.floor() as usize, x - x.floor());
    v[i] + (v[(i + 1).min(v.len() - 1)] - v[i]) * f
}

/// The ensemble CRPS of K samples x against the truth y: E|X − y| − ½ E|X − X'| (the sample
/// estimator; equals the absolute error when every sample is the same). Leaves `x` sorted.
pub fn crps(x: &mut [f64], y: f64) -> f64 {
    let k = x.len() as f64;
    x.sort_by(f64::total_cmp);
    let e1 = x.iter().map(|v| (v - y).abs()).sum::<f64>() / k;
    // Σ_i Σ_j |x_i − x_j| = 2 Σ_i (2i − k + 1) x_(i) over the sorted samples.
    let e2 = 2.0 * x.iter().enumerate().map(|(i, v)| (2.0 * i as f64 - k + 1.0) * v).sum::<f64>() / (k * k);
    e1 - 0.5 * e2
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
/// horizon (`best_of_k`), each averaged over windows. Also the mean-of-K error at every step.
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
    let per_window: Vec<(Vec<f64>, Vec<f64>)> = preds
        .par_iter()
        .zip(truths)
        .map(|(samples, truth)| {
            let d: Vec<Vec<f64>> = samples.iter().map(|s| s.iter().zip(truth).map(|(p, t)| dist(p, t)).collect()).collect();
            let k = d.len().max(1) as f64;
            let mean: Vec<f64> = (0..h).map(|j| d.iter().map(|row| row[j]).sum::<f64>() / k).collect();
            let best =
                d.iter().min_by(|a, b| a.iter().sum::<f64>().total_cmp(&b.iter().sum::<f64>())).cloned().unwrap_or_else(|| vec![0.0; h]);
            (mean, best)
        })
        .collect();
    let mut per_step = vec![0.0; h];
    let mut best_step = vec![0.0; h];
    for (m, b) in &per_window {
        for j in 0..h {
            per_step[j] += m[j] / n;
            best_step[j] += b[j] / n;
        }
    }
    SampleErrors {
        mean_of_k: horizons.iter().map(|&(j, label)| (label, per_step[j])).collect(),
        best_of_k: horizons.iter().map(|&(j, label)| (label, best_step[j])).collect(),
        per_step,
    }
}

/// See [`sample_distance_errors`].
#[derive(Debug, Clone)]
pub struct SampleErrors {
    pub mean_of_k: Vec<(f64, f64)>,
    pub best_of_k: Vec<(f64, f64)>,
    pub per_step: Vec<f64>,
}

/// The metric table's columns: (column, unit, meaning), kept in `metrics.parquet` as field
/// metadata.
const METRICS_DICTIONARY: &[(&str, &str, &str)] = &[
    ("dataset", "", "the domain's dataset the row scores (absent where a domain has one)"),
    ("model", "", "the model scored (a `*_steps_study` model: the same model at other sampling steps)"),
    ("sampling_steps", "", "sampling steps of a generative model; 0 for deterministic baselines"),
    ("seed", "", "evaluation seed (the samples' noise)"),
    ("aggregate", "", "mean_of_k (the mean over K samples), best_of_k (the best sample), ensemble (the K samples as a distribution)"),
    ("k", "", "samples drawn per window"),
    ("metric", "", "what is measured (mae, rmse, crps, coverage_80, ade_km, ...); the row's unit column gives its unit"),
    ("feature", "", "the feature it is measured on"),
    ("horizon_min", "min", "the horizon label, minutes ahead of the last history point"),
    ("value", "", "the metric's value, in the row's unit"),
    ("unit", "", "the unit of value on this row"),
];

/// Metric rows as a flat table (a `dataset` column first when the rows carry one), with each
/// row's unit from the domain's `unit_of` and every column's meaning as field metadata.
pub fn metrics_to_batch(rows: &[MetricRow], unit_of: &dyn Fn(&MetricRow) -> &'static str) -> RecordBatch {
    let with_dataset = rows.iter().any(|r| r.dataset.is_some());
    let mut fields = Vec::new();
    if with_dataset {
        fields.push(Field::new("dataset", DataType::Utf8, false));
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
    let schema = super::parquet::documented(fields, METRICS_DICTIONARY);
    let s = |f: fn(&MetricRow) -> &str| -> ArrayRef { Arc::new(StringArray::from_iter_values(rows.iter().map(f))) };
    let mut cols: Vec<ArrayRef> = Vec::new();
    if with_dataset {
        cols.push(s(|r| r.dataset.as_deref().unwrap_or("")));
    }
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
    RecordBatch::try_new(schema, cols).expect("columns match the metrics schema")
}

/// Evenly spaced windows, at most `n` (0 = all): the same subset for every model.
pub fn subset<T: Clone>(v: &[T], n: usize) -> Vec<T> {
    if n == 0 || v.len() <= n {
        return v.to_vec();
    }
    (0..n).map(|i| v[i * v.len() / n].clone()).collect()
}
