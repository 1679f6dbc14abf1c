//! Evaluate: test windows → `evaluate/metrics.{parquet,json}` (flat rows, see [`MetricRow`]).

use std::path::Path;
use std::sync::Arc;

use anyhow::Result;
use arrow_array::{ArrayRef, BooleanArray, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow_schema::{DataType, Field};

use super::train::ModelCard;
use super::window::read_windows;
use crate::domains::forecast::config::ForecastConfig;
use crate::domains::forecast::metrics::{distribution_rows, evaluate, implausible_share, training_envelope, Envelope};
use crate::domains::forecast::models::baselines::{ConstantVelocity, KalmanCv};
use crate::domains::forecast::models::{Forecaster, Replicas};
use crate::engine::metrics::{score_models, subset, write_metrics, MetricRow};
use crate::engine::models::Generative;
use crate::engine::stage::StageSummary;

/// The windows of one split, or of all three in split order.
pub fn scored_windows(
    window_dir: &Path,
    split: crate::domains::forecast::config::EvalSplit,
) -> Result<Vec<crate::domains::forecast::data::Window>> {
    let names: &[&str] = match split {
        crate::domains::forecast::config::EvalSplit::All => &super::window::SPLITS,
        one => &[one.name()],
    };
    let mut out = Vec::new();
    for n in names {
        out.extend(read_windows(&window_dir.join(format!("{n}.parquet")))?);
    }
    Ok(out)
}

/// Every model scored: the baselines, and when there are windows and a normalisation, the
/// learnt ones with their sampling-steps studies.
#[allow(clippy::type_complexity)]
fn load_models(
    window_dir: &Path,
    train_dir: &Path,
    fcfg: &ForecastConfig,
    test: &[crate::domains::forecast::data::Window],
    envelope: &Envelope,
) -> Result<(Vec<Box<dyn Forecaster>>, Vec<(StepTiming, Vec<MetricRow>)>)> {
    let mut models: Vec<Box<dyn Forecaster>> = vec![Box::new(ConstantVelocity), Box::new(KalmanCv(fcfg.evaluate.kalman))];
    // The models' own normalisation (their card's): for models adopted from another store it is
    // not this store's.
    let card: Option<ModelCard> = crate::engine::util::read_json_if_present(&train_dir.join(Generative::Tcfm.name()).join("model.json"))?;
    let norm = match card {
        Some(c) => Some(c.domain.normalisation),
        None => super::train::metadata(window_dir)?.normalisation,
    };
    let mut study = Vec::new();
    if let (Some(_), false) = (norm.as_ref(), test.is_empty()) {
        // Every replica the train directory holds (an adopted run brings its own count).
        let replicas = crate::engine::models::card::replica_dirs(train_dir);
        models.push(Box::new(Replicas(replicas.iter().map(|d| load_flightbert(d, fcfg, test)).collect::<Result<Vec<_>>>()?)));
        for model in Generative::ALL {
            let n = fcfg.models.sampling_steps_of(model);
            models.push(Box::new(load_replicas(&replicas, model, fcfg, n)?));
            study.extend(steps_study(test, &replicas, model, fcfg, envelope)?);
        }
    }
    Ok((models, study))
}

/// One U-Net model's replicas (see [`crate::engine::models::card::replica_dirs`]), sampling with `steps`.
fn load_replicas(
    replicas: &[std::path::PathBuf],
    model: Generative,
    fcfg: &ForecastConfig,
    steps: usize,
) -> Result<Replicas<crate::domains::forecast::models::tcfm::TcfmForecaster>> {
    Ok(Replicas(replicas.iter().map(|d| super::train::load_model(d, model, &fcfg.models, steps)).collect::<Result<Vec<_>>>()?))
}

/// The evaluation's side outputs the report reads: adopted models, the steps study, the
/// plausibility envelope, error curves, examples and per-window errors.
fn write_studies(
    train_dir: &Path,
    out_dir: &Path,
    timings: &[StepTiming],
    plaus: &Plausibility,
    curves: &[ErrorCurve],
    examples: &[Example],
    per_window: &[WindowErrors],
) -> Result<()> {
    // Which models these are, for the report, when they were trained on another store.
    match crate::engine::util::read_json_if_present::<super::train::Adopted>(&train_dir.join("adopted.json"))? {
        Some(a) => crate::engine::util::write_json_atomic(&out_dir.join("adopted.json"), &a)?,
        None => {
            let _ = std::fs::remove_file(out_dir.join("adopted.json"));
        }
    }
    crate::engine::util::write_json_atomic(&out_dir.join("steps_study.json"), &timings)?;
    crate::engine::util::write_json_atomic(&out_dir.join("plausibility.json"), &plaus)?;
    crate::engine::util::write_json_atomic(&out_dir.join("curves.json"), &curves)?;
    crate::engine::util::write_json_atomic(&out_dir.join("examples.json"), &examples)?;
    crate::engine::parquet::write_parquet_atomic(&out_dir.join("window_errors.parquet"), &WindowErrors::batch(per_window))?;
    Ok(())
}

/// When at least this share of the scored windows' last history points lie between raw reports
/// more than one grid step apart, the first step is also scored on the other windows alone
/// (metric `mae_last_reported`). On such a point constant velocity extrapolates a line the
/// resample stage drew, so its first step there is the interpolation's own: a store reporting
/// every 60 s on a 30-s grid makes it exact for every other window (n202ga), and the first step
/// over all windows then measures the store's report rate, not the forecaster. Below the share
/// (savan + ga's test windows: 4 %) the two scores differ by noise, and no row is written.
pub const SPARSE_SHARE: f64 = 0.1;

/// Per window, the time between the raw reports its last history point was interpolated from
/// (s, 0 where one sits on it; `resample/points.parquet`'s `source_gap_s`); `None` for all when
/// that file is not there, for one when it does not hold the point.
pub fn last_point_gaps(resample_dir: &Path, windows: &[crate::domains::forecast::data::Window], step_s: i64) -> Result<Vec<Option<i64>>> {
    use crate::engine::parquet::{column, read_batches};
    let path = resample_dir.join("points.parquet");
    if windows.is_empty() || !path.exists() {
        return Ok(vec![None; windows.len()]);
    }
    let want: std::collections::HashSet<&str> = windows.iter().map(|w| w.flight_id.as_str()).collect();
    let mut gaps = std::collections::HashMap::new();
    for b in read_batches(&path)? {
        let b = b?;
        let (ids, t, gap) = (
            column::<StringArray>(&b, "flight_id")?,
            column::<super::points::TimeArray>(&b, "time")?,
            column::<Int64Array>(&b, "source_gap_s")?,
        );
        for i in 0..b.num_rows() {
            if want.contains(ids.value(i)) {
                gaps.insert((ids.value(i).to_string(), super::points::secs(t, i)), gap.value(i));
            }
        }
    }
    Ok(windows.iter().map(|w| gaps.get(&(w.flight_id.clone(), w.forecast_time(step_s))).copied()).collect())
}

/// Which windows end their history within one grid step of a raw report, when enough of the
/// others do not for that to matter ([`SPARSE_SHARE`]); `None`: score all alike.
fn last_reported(gaps: &[Option<i64>], step_s: i64) -> Option<Vec<bool>> {
    let known: Vec<i64> = gaps.iter().flatten().copied().collect();
    let sparse = known.iter().filter(|&&g| g > step_s).count();
    let enough = !known.is_empty() && sparse as f64 >= SPARSE_SHARE * gaps.len() as f64 && sparse < known.len();
    enough.then(|| gaps.iter().map(|g| g.is_some_and(|g| g <= step_s)).collect())
}

/// The first step's mean-of-K MAE per feature on the windows `keep` marks (metric
/// `mae_last_reported`, horizon 0), and the share of the scored windows they are
/// (`last_reported_share`, feature `pos`).
fn first_step_rows(
    model: &str,
    steps: i64,
    seed: u64,
    preds: &[Vec<Vec<[f64; 3]>>],
    truths: &[Vec<[f64; 3]>],
    keep: &[bool],
    step_s: i64,
) -> Vec<MetricRow> {
    let p: Vec<Vec<Vec<[f64; 3]>>> = preds.iter().zip(keep).filter(|(_, &k)| k).map(|(x, _)| x.clone()).collect();
    let t: Vec<Vec<[f64; 3]>> = truths.iter().zip(keep).filter(|(_, &k)| k).map(|(x, _)| x.clone()).collect();
    let mut rows: Vec<MetricRow> = evaluate(model, steps, seed, &p, &t, step_s)
        .into_iter()
        .filter(|r| r.metric == "mae" && r.aggregate == "mean_of_k" && r.horizon_min == 0.0)
        .map(|r| MetricRow { metric: "mae_last_reported".into(), ..r })
        .collect();
    if let Some(first) = rows.first() {
        let share = p.len() as f64 / preds.len().max(1) as f64;
        rows.push(MetricRow { metric: "last_reported_share".into(), feature: "pos".into(), value: share, ..first.clone() });
    }
    rows
}

pub fn run(window_dir: &Path, train_dir: &Path, fcfg: &ForecastConfig, out_dir: &Path) -> Result<StageSummary> {
    let t0 = std::time::Instant::now();
    let cfg = &fcfg.evaluate;
    let step_s = fcfg.resample.step_s;
    let mut s = StageSummary::new("evaluate");
    let test = subset(&scored_windows(window_dir, cfg.split)?, fcfg.models.eval_windows);
    s.rows_in = test.len() as u64;
    let lasts: Vec<[f64; 3]> = test.iter().map(|w| *w.history.last().unwrap_or(&[0.0; 3])).collect();
    let plaus = plausibility(window_dir, train_dir, &test, &lasts, step_s)?;
    let (models, study) = load_models(window_dir, train_dir, fcfg, &test, &plaus.envelope)?;
    let histories: Vec<Vec<[f64; 3]>> = test.iter().map(|w| w.history.clone()).collect();
    // For the report's plots: per-step error curves (mean of K, seed 0) and a few examples.
    let mut curves: Vec<ErrorCurve> = Vec::new();
    let n_examples = test.len().min(3);
    let mut examples: Vec<Example> = (0..n_examples)
        .map(|i| {
            let w = &test[i * test.len() / n_examples.max(1)];
            Example { flight_id: w.flight_id.clone(), history: w.history.clone(), truth: w.future.clone(), forecasts: Default::default() }
        })
        .collect();
    let example_idx: Vec<usize> = (0..n_examples).map(|i| i * test.len() / n_examples.max(1)).collect();
    let truths: Vec<Vec<[f64; 3]>> = test.iter().map(|w| w.future.clone()).collect();
    // The resample stage's points sit beside the window stage's (one workdir).
    let gaps = last_point_gaps(&window_dir.with_file_name("resample"), &test, step_s)?;
    let reported = last_reported(&gaps, step_s);
    let mut per_window = Vec::new();
    let seeds: Vec<u64> = (0..cfg.seeds).collect();
    let future = truths.first().map_or(0, |t| t.len());
    let mut rows = score_models(
        &models,
        &seeds,
        |m| m.deterministic(),
        |m, seed| {
            let preds = m.forecast_batch(&histories, future, step_s as f64, cfg.k, seed)?;
            let mut r = evaluate(&m.name(), m.sampling_steps(), seed, &preds, &truths, step_s);
            // A sampler has coverage and plausibility rows; FlightBERT-style trained more than once
            // is no longer `deterministic` (each seed its training), yet still one point forecast.
            let generative = m.sampling_steps() > 0;
            r.extend(distribution_rows(
                &m.name(),
                m.sampling_steps(),
                seed,
                &preds,
                &truths,
                &lasts,
                step_s,
                Some(&plaus.envelope),
                generative,
            ));
            if let Some(keep) = &reported {
                r.extend(first_step_rows(&m.name(), m.sampling_steps(), seed, &preds, &truths, keep, step_s));
            }
            per_window.push(WindowErrors::of(&m.name(), seed, &test, &preds, &gaps, step_s));
            if seed == 0 {
                curves.push(ErrorCurve { model: m.name(), km: per_step_error(&preds, &truths) });
                for (e, &i) in examples.iter_mut().zip(&example_idx) {
                    e.forecasts.insert(m.name(), preds[i].clone());
                }
            }
            Ok(r)
        },
    )?;
    s.add("models", models.len() as u64);
    if test.is_empty() {
        tracing::warn!("the test split holds no window: no metrics");
    }
    let timings: Vec<StepTiming> = study.iter().map(|(t, _)| t.clone()).collect();
    for (_, r) in study {
        rows.extend(r);
    }
    write_studies(train_dir, out_dir, &timings, &plaus, &curves, &examples, &per_window)?;
    s.rows_out = rows.len() as u64;
    write_metrics(out_dir, &rows, &[], &crate::domains::forecast::metrics::unit)?;
    s.seconds = t0.elapsed().as_secs_f64();
    Ok(s)
}

/// The training flights' envelope and how much of the test truth itself lies outside it (the
/// floor a model's `implausible_share` is read against: about 0.1 % by construction).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Plausibility {
    pub envelope: Envelope,
    pub test_truth_share: f64,
}

/// The envelope of a trained run's training flights: adopted models bring theirs (see
/// `train::adopt`), else it is fitted on the run's train windows.
pub fn trained_envelope(train_dir: &Path, window_dir: &Path, step_s: i64) -> Result<Envelope> {
    Ok(match crate::engine::util::read_json_if_present::<Envelope>(&train_dir.join("envelope.json"))? {
        Some(e) => e,
        None => training_envelope(&read_windows(&window_dir.join("train.parquet"))?, step_s),
    })
}

fn plausibility(
    window_dir: &Path,
    train_dir: &Path,
    test: &[crate::domains::forecast::data::Window],
    lasts: &[[f64; 3]],
    step_s: i64,
) -> Result<Plausibility> {
    let envelope = trained_envelope(train_dir, window_dir, step_s)?;
    let truths: Vec<Vec<Vec<[f64; 3]>>> = test.iter().map(|w| vec![w.future.clone()]).collect();
    Ok(Plausibility { envelope, test_truth_share: implausible_share(&truths, lasts, &envelope, step_s as f64) })
}

/// Wall time of T-CFM sampling at one number of Euler steps.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct StepTiming {
    pub model: String,
    pub sampling_steps: usize,
    pub windows: usize,
    pub k: usize,
    pub seconds_per_window: f64,
}

/// Accuracy and time per window of T-CFM at each N of `models.steps_study`, over all seeds.
fn steps_study(
    test: &[crate::domains::forecast::data::Window],
    replicas: &[std::path::PathBuf],
    model: Generative,
    fcfg: &ForecastConfig,
    env: &Envelope,
) -> Result<Vec<(StepTiming, Vec<MetricRow>)>> {
    let windows = subset(test, fcfg.models.steps_study_windows);
    let histories: Vec<Vec<[f64; 3]>> = windows.iter().map(|w| w.history.clone()).collect();
    let lasts: Vec<[f64; 3]> = histories.iter().map(|h| *h.last().unwrap_or(&[0.0; 3])).collect();
    let truths: Vec<Vec<[f64; 3]>> = windows.iter().map(|w| w.future.clone()).collect();
    let future = truths.first().map_or(0, |t| t.len());
    let k = fcfg.evaluate.k;
    let mut out = Vec::new();
    // One load of the weights; only the number of steps changes between runs.
    let mut m = load_replicas(replicas, model, fcfg, 1)?;
    let name = model.name();
    for &n in &fcfg.models.steps_study {
        for r in &mut m.0 {
            r.steps = n;
        }
        let mut rows = Vec::new();
        let mut secs = 0.0;
        for seed in 0..fcfg.evaluate.seeds {
            let t0 = std::time::Instant::now();
            let preds = m.forecast_batch(&histories, future, fcfg.resample.step_s as f64, k, seed)?;
            secs += t0.elapsed().as_secs_f64();
            let study = format!("{name}_steps_study");
            rows.extend(evaluate(&study, n as i64, seed, &preds, &truths, fcfg.resample.step_s));
            rows.extend(distribution_rows(&study, n as i64, seed, &preds, &truths, &lasts, fcfg.resample.step_s, Some(env), true));
        }
        let per_window = secs / (fcfg.evaluate.seeds as f64 * windows.len().max(1) as f64);
        out.push((StepTiming { model: name.into(), sampling_steps: n, windows: windows.len(), k, seconds_per_window: per_window }, rows));
    }
    Ok(out)
}

/// Mean geodesic error (km) of the mean-of-K forecast at every future step.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct ErrorCurve {
    pub model: String,
    pub km: Vec<f64>,
}

/// One test window with every model's samples, for the map plot.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Example {
    pub flight_id: String,
    pub history: Vec<[f64; 3]>,
    pub truth: Vec<[f64; 3]>,
    pub forecasts: std::collections::BTreeMap<String, Vec<Vec<[f64; 3]>>>,
}

/// One model's scores per test window at the report's horizons and evaluation seed (a
/// deterministic model: seed 0 only): `evaluate/window_errors.parquet`, for per-flight analysis
/// and the report's intervals over the test flights. Errors are the mean of K's, as in the
/// tables; CRPS and the 80 % band's hit are the ensemble's, by the metric rows' definition.
struct WindowErrors {
    model: String,
    seed: u64,
    rows: Vec<WindowRow>,
}

/// (window_id, flight_id, forecast_time, horizon_min, error_km, alt_error_ft, CRPS per feature,
/// 80 % band holds the truth per feature, the last history point's source gap)
type WindowRow = (i64, String, i64, f64, f64, f64, [f64; 3], [bool; 3], Option<i64>);

impl WindowErrors {
    fn of(
        model: &str,
        seed: u64,
        test: &[crate::domains::forecast::data::Window],
        preds: &[Vec<Vec<[f64; 3]>>],
        gaps: &[Option<i64>],
        step_s: i64,
    ) -> Self {
        use crate::domains::forecast::metrics::{cell_score, COVERAGE_LEVELS};
        let band80 = COVERAGE_LEVELS.iter().position(|&l| l == 80).expect("80 % is a scored band");
        let mut rows = Vec::new();
        let mut x = Vec::new();
        for ((w, p), gap) in test.iter().zip(preds).zip(gaps) {
            let m = crate::domains::forecast::metrics::mean_sample(p);
            let forecast_time = w.forecast_time(step_s);
            for (j, minutes) in crate::domains::forecast::metrics::horizons(step_s, w.future.len()) {
                let alt_ft = (m[j][2] - w.future[j][2]) * crate::domains::forecast::metrics::FT_PER_M;
                let scores = [0, 1, 2].map(|f| cell_score(&mut x, p, &w.future, j, f));
                rows.push((
                    w.window_id,
                    w.flight_id.clone(),
                    forecast_time,
                    minutes,
                    crate::domains::forecast::metrics::geodesic_km(&m[j], &w.future[j]),
                    alt_ft,
                    scores.map(|(c, _)| c),
                    scores.map(|(_, held)| held[band80]),
                    *gap,
                ));
            }
        }
        Self { model: model.into(), seed, rows }
    }

    fn batch(all: &[WindowErrors]) -> RecordBatch {
        let rows = || all.iter().flat_map(|e| e.rows.iter().map(move |r| (e, r)));
        let mut fields = vec![
            Field::new("model", DataType::Utf8, false),
            Field::new("seed", DataType::Int64, false),
            Field::new("window_id", DataType::Int64, false),
            Field::new("flight_id", DataType::Utf8, false),
            super::points::time_field("forecast_time"),
            Field::new("horizon_min", DataType::Float64, false),
            Field::new("error_km", DataType::Float64, false),
            Field::new("alt_error_ft", DataType::Float64, false),
        ];
        let mut cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from_iter_values(rows().map(|(e, _)| e.model.as_str()))),
            Arc::new(Int64Array::from_iter_values(rows().map(|(e, _)| e.seed as i64))),
            Arc::new(Int64Array::from_iter_values(rows().map(|(_, r)| r.0))),
            Arc::new(StringArray::from_iter_values(rows().map(|(_, r)| r.1.as_str()))),
            super::points::time_array(rows().map(|(_, r)| r.2)),
            Arc::new(Float64Array::from_iter_values(rows().map(|(_, r)| r.3))),
            Arc::new(Float64Array::from_iter_values(rows().map(|(_, r)| r.4))),
            Arc::new(Float64Array::from_iter_values(rows().map(|(_, r)| r.5))),
        ];
        for (f, name) in WINDOW_FEATURES.iter().enumerate() {
            fields.push(Field::new(format!("crps_{name}"), DataType::Float64, false));
            cols.push(Arc::new(Float64Array::from_iter_values(rows().map(|(_, r)| r.6[f]))));
        }
        for (f, name) in WINDOW_FEATURES.iter().enumerate() {
            fields.push(Field::new(format!("in_band_80_{name}"), DataType::Boolean, false));
            cols.push(Arc::new(BooleanArray::from(rows().map(|(_, r)| r.7[f]).collect::<Vec<bool>>())));
        }
        fields.push(Field::new("last_point_source_gap_s", DataType::Int64, true));
        cols.push(Arc::new(Int64Array::from(rows().map(|(_, r)| r.8).collect::<Vec<Option<i64>>>())));
        RecordBatch::try_new(super::points::documented(fields), cols).expect("window error columns match their schema")
    }
}

/// The features of `window_errors.parquet`'s per-feature columns, in position order.
pub const WINDOW_FEATURES: [&str; 3] = ["lon", "lat", "alt_ft"];

fn per_step_error(preds: &[Vec<Vec<[f64; 3]>>], truths: &[Vec<[f64; 3]>]) -> Vec<f64> {
    let h = truths.first().map_or(0, |t| t.len());
    let mut km = vec![0.0; h];
    for (p, t) in preds.iter().zip(truths) {
        let m = crate::domains::forecast::metrics::mean_sample(p);
        for j in 0..h {
            km[j] += crate::domains::forecast::metrics::geodesic_km(&m[j], &t[j]) / truths.len() as f64;
        }
    }
    km
}

fn load_flightbert(
    train_dir: &Path,
    fcfg: &ForecastConfig,
    test: &[crate::domains::forecast::data::Window],
) -> Result<crate::domains::forecast::models::flightbert::FlightBertForecaster> {
    use burn::store::{BurnpackStore, ModuleSnapshot};
    let device = fcfg.models.device.device()?;
    let (t, h) = (test[0].history.len(), test[0].future.len());
    let mut net = crate::domains::forecast::models::flightbert::FlightBert::new(&fcfg.models.flightbert, t, h, &device);
    let path = train_dir.join("flightbert/model.bpk");
    let mut store = BurnpackStore::from_file(&path).auto_extension(false);
    net.load_from(&mut store).map_err(|e| anyhow::anyhow!("loading {}: {e:?}", path.display()))?;
    Ok(crate::domains::forecast::models::flightbert::FlightBertForecaster { net, device, decode: fcfg.models.flightbert.decode })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domains::forecast::data::Window;
    use crate::domains::forecast::stages::points::Point;
    use crate::domains::forecast::stages::resample::{resample_flight, resampled_to_batch};

    /// A jet reporting every 60 s put on a 30-s grid: every other grid point is a drawn line.
    /// The windows ending on those are told apart from those ending on a report, by the
    /// resample stage's own file.
    #[test]
    fn windows_ending_between_sparse_reports_are_found_from_the_resampled_points() {
        let pts: Vec<Point> = (0..40)
            .map(|i| Point {
                icao24: 1,
                callsign: None,
                time: 60 * i,
                lat: 40.0 + 0.02 * i as f64 + 0.001 * ((i * i) % 7) as f64,
                lon: 5.0,
                alt_m: 10_000.0,
                velocity: 250.0,
                heading: 0.0,
                vertrate: 0.0,
                onground: None,
                contact_gap_s: 60,
            })
            .collect();
        let r = resample_flight("jet", &pts, 30);
        let d = tempfile::tempdir().unwrap();
        crate::engine::parquet::write_parquet_atomic(&d.path().join("points.parquet"), &resampled_to_batch(std::slice::from_ref(&r)))
            .unwrap();
        let at = |k: usize, flight: &str| Window {
            window_id: k as i64,
            flight_id: flight.into(),
            start_time: r.time[k],
            history: (k..k + 10).map(|i| [r.lon[i], r.lat[i], r.alt_m[i]]).collect(),
            future: (k + 10..k + 20).map(|i| [r.lon[i], r.lat[i], r.alt_m[i]]).collect(),
        };
        let windows: Vec<Window> = (0..20).map(|k| at(k, "jet")).chain([at(0, "another")]).collect();
        let gaps = last_point_gaps(d.path(), &windows, 30).unwrap();
        // The last history point, index k + 9, sits on a report when it is even (t = 30·(k + 9)).
        for (k, g) in gaps[..20].iter().enumerate() {
            assert_eq!(*g, Some(if (k + 9) % 2 == 0 { 0 } else { 60 }), "window {k}");
        }
        assert_eq!(gaps[20], None, "a flight the file does not hold is not known");
        let keep = last_reported(&gaps, 30).expect("half the windows end on drawn lines");
        assert_eq!(keep.iter().filter(|&&k| k).count(), 10);
        // Constant velocity is exact on the drawn ones, and only there.
        for (w, &kept) in windows[..20].iter().zip(&keep) {
            let (a, b) = (w.history[8], w.history[9]);
            let err = (b[1] + (b[1] - a[1]) - w.future[0][1]).abs();
            assert_eq!(err < 1e-9, !kept, "window {}: {err}", w.window_id);
        }
        assert!(last_point_gaps(&d.path().join("none"), &windows, 30).unwrap().iter().all(Option::is_none));
    }

    #[test]
    fn the_first_step_is_scored_apart_only_where_enough_windows_end_on_drawn_lines() {
        // 5 of 100 windows between sparse reports: all scored alike.
        let few: Vec<Option<i64>> = (0..100).map(|i| Some(if i < 5 { 120 } else { 5 })).collect();
        assert_eq!(last_reported(&few, 30), None);
        let many: Vec<Option<i64>> = (0..100).map(|i| Some(if i < 40 { 120 } else { 5 })).collect();
        let keep = last_reported(&many, 30).unwrap();
        assert!(keep[..40].iter().all(|k| !k) && keep[40..].iter().all(|&k| k));
        assert_eq!(last_reported(&[Some(120); 10], 30), None, "nothing left to score apart");
        assert_eq!(last_reported(&[None; 10], 30), None);
        // The rows are the kept windows' first-step MAE (the others' large errors left out).
        let truth: Vec<Vec<[f64; 3]>> = (0..4).map(|_| vec![[0.0, 0.0, 0.0]; 60]).collect();
        let preds: Vec<Vec<Vec<[f64; 3]>>> =
            [0.1, 0.3, 5.0, 9.0].iter().map(|&e| vec![vec![[e, -e, 0.0]; 60], vec![[e, -e, 0.0]; 60]]).collect();
        let rows = first_step_rows("tcfm", 10, 2, &preds, &truth, &[true, true, false, false], 30);
        let get = |metric: &str, f: &str| rows.iter().find(|r| r.metric == metric && r.feature == f).map(|r| r.value);
        assert!((get("mae_last_reported", "lon").unwrap() - 0.2).abs() < 1e-12, "{rows:?}");
        assert!((get("mae_last_reported", "lat").unwrap() - 0.2).abs() < 1e-12);
        assert_eq!(get("last_reported_share", "pos"), Some(0.5));
        assert!(rows.iter().all(|r| r.horizon_min == 0.0 && r.seed == 2 && r.model == "tcfm"));
    }
}
