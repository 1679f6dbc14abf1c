//! `pipeline predict`: K sampled futures for one history from a trained model folder.

use std::path::Path;

use anyhow::{bail, Context, Result};
use serde::Serialize;

use crate::domains::forecast::models::tcfm::TcfmForecaster;
use crate::domains::forecast::models::{Forecaster, Pos};

/// How `pipeline predict` prints its forecast.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// One object: the settings, any warnings, the per-step mean and bands, and every sample.
    Json,
    /// One row per future step: its time offset, the samples' mean and their 50/80/95 % bands.
    Csv,
    /// One row per sample and future step (long format).
    SamplesCsv,
}

/// One future point of a sample.
#[derive(Serialize)]
pub struct Point {
    /// Seconds after the last history point.
    pub offset_s: i64,
    pub lon: f64,
    pub lat: f64,
    pub alt_m: f64,
}

/// A central band of the samples at one step: [low, high] per feature.
#[derive(Serialize, Clone, Debug)]
pub struct Band {
    pub lon: [f64; 2],
    pub lat: [f64; 2],
    pub alt_m: [f64; 2],
}

/// The samples at one future step: their mean and central bands.
#[derive(Serialize, Clone, Debug)]
pub struct Step {
    pub offset_s: i64,
    /// The mean of the K samples.
    pub lon: f64,
    pub lat: f64,
    pub alt_m: f64,
    pub band_50: Band,
    pub band_80: Band,
    pub band_95: Band,
}

#[derive(Serialize)]
pub struct Prediction {
    pub model: String,
    pub sampling_steps: usize,
    pub step_s: i64,
    pub k: usize,
    pub seed: u64,
    /// Where the history lies outside the positions the model was trained on (it is forecast
    /// anyway: say so rather than extrapolate without a word).
    pub warnings: Vec<String>,
    pub steps: Vec<Step>,
    /// samples[s][j]: sample s at future step j (j = 0 one step after the last history point).
    pub samples: Vec<Vec<Point>>,
}

impl Prediction {
    fn new(model: String, sampling_steps: usize, step_s: i64, seed: u64, warnings: Vec<String>, raw: &[Vec<Pos>]) -> Self {
        let offset = |j: usize| (j as i64 + 1) * step_s;
        let samples: Vec<Vec<Point>> = raw
            .iter()
            .map(|s| s.iter().enumerate().map(|(j, p)| Point { offset_s: offset(j), lon: p[0], lat: p[1], alt_m: p[2] }).collect())
            .collect();
        let steps = steps_of(raw, step_s);
        Self { model, sampling_steps, step_s, k: raw.len(), seed, warnings, steps, samples }
    }
}

/// Per future step of K samples: their mean and central 50/80/95 % bands.
pub fn steps_of(raw: &[Vec<Pos>], step_s: i64) -> Vec<Step> {
    let offset = |j: usize| (j as i64 + 1) * step_s;
    let future = raw.first().map_or(0, |s| s.len());
    (0..future)
        .map(|j| {
            let col = |f: usize| -> Vec<f64> {
                let mut c: Vec<f64> = raw.iter().map(|s| s[j][f]).collect();
                c.sort_by(f64::total_cmp);
                c
            };
            let cols = [col(0), col(1), col(2)];
            // In the samples' order, not the sorted one: the same sum as the samples give.
            let mean = |f: usize| raw.iter().map(|s| s[j][f]).sum::<f64>() / raw.len() as f64;
            let band = |level: f64| {
                let q = |f: usize, p: f64| crate::engine::metrics::ensemble_quantile_sorted(&cols[f], p);
                let lh = |f: usize| [q(f, (1.0 - level) / 2.0), q(f, (1.0 + level) / 2.0)];
                Band { lon: lh(0), lat: lh(1), alt_m: lh(2) }
            };
            Step {
                offset_s: offset(j),
                lon: mean(0),
                lat: mean(1),
                alt_m: mean(2),
                band_50: band(0.5),
                band_80: band(0.8),
                band_95: band(0.95),
            }
        })
        .collect()
}

/// Prints a forecast in `format`.
pub fn write(p: &Prediction, format: Format, out: &mut dyn std::io::Write) -> Result<()> {
    match format {
        Format::Json => writeln!(out, "{}", serde_json::to_string_pretty(p)?)?,
        Format::Csv => {
            writeln!(out, "offset_s,lon,lat,alt_m,lon_lo50,lon_hi50,lat_lo50,lat_hi50,alt_m_lo50,alt_m_hi50,lon_lo80,lon_hi80,lat_lo80,lat_hi80,alt_m_lo80,alt_m_hi80,lon_lo95,lon_hi95,lat_lo95,lat_hi95,alt_m_lo95,alt_m_hi95")?;
            for s in &p.steps {
                let b = |b: &Band| format!("{},{},{},{},{},{}", b.lon[0], b.lon[1], b.lat[0], b.lat[1], b.alt_m[0], b.alt_m[1]);
                writeln!(out, "{},{},{},{},{},{},{}", s.offset_s, s.lon, s.lat, s.alt_m, b(&s.band_50), b(&s.band_80), b(&s.band_95))?;
            }
        }
        Format::SamplesCsv => {
            writeln!(out, "sample,offset_s,lon,lat,alt_m")?;
            for (i, s) in p.samples.iter().enumerate() {
                for q in s {
                    writeln!(out, "{i},{},{},{},{}", q.offset_s, q.lon, q.lat, q.alt_m)?;
                }
            }
        }
    }
    out.flush()?;
    Ok(())
}

/// Impossible positions are errors (a unit mix-up: feet for metres); positions outside the
/// training flights' range are forecast with a warning.
fn check_history(h: &[Pos], norm: &crate::domains::forecast::data::Normalisation, path: &Path) -> Result<Vec<String>> {
    for (i, p) in h.iter().enumerate() {
        let at = || format!("{}: history point {}", path.display(), i + 1);
        anyhow::ensure!(p.iter().all(|v| v.is_finite()), "{}: not a finite number", at());
        anyhow::ensure!(
            (-180.0..=180.0).contains(&p[0]) && (-90.0..=90.0).contains(&p[1]),
            "{}: lon {} / lat {} are not WGS84 degrees",
            at(),
            p[0],
            p[1]
        );
        anyhow::ensure!(
            (-1_000.0..=25_000.0).contains(&p[2]),
            "{}: alt_m {} is not an aircraft altitude in metres (feet? divide by 3.28084)",
            at(),
            p[2]
        );
    }
    let mut warnings = Vec::new();
    for (f, (name, r)) in crate::domains::forecast::stages::window::FEATURES.iter().zip(norm.ranges()).enumerate() {
        let slack = 0.1 * (r.max - r.min).abs();
        let (lo, hi) = h.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p[f]), b.max(p[f])));
        if lo < r.min - slack || hi > r.max + slack {
            warnings.push(format!(
                "{name} of the history spans {lo:.4} to {hi:.4}, outside the training flights' {:.4} to {:.4}: the forecast extrapolates",
                r.min, r.max
            ));
        }
    }
    for w in &warnings {
        eprintln!("warning: {w}");
    }
    Ok(warnings)
}

/// Reads a history as CSV (header with lon, lat, alt_m) or JSON ({"history": [[lon, lat, alt_m], ...]}).
pub fn read_history(path: &Path) -> Result<Vec<Pos>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    if path.extension().is_some_and(|e| e == "json") {
        #[derive(serde::Deserialize)]
        struct H {
            history: Vec<Pos>,
        }
        let h: H = serde_json::from_str(&text)
            .with_context(|| format!("{}: expected {{\"history\": [[lon, lat, alt_m], ...]}}", path.display()))?;
        return Ok(h.history);
    }
    let mut rdr = csv::Reader::from_reader(text.as_bytes());
    let header = rdr.headers()?.clone();
    let col = |n: &str| header.iter().position(|h| h.trim() == n).with_context(|| format!("{}: no column {n:?}", path.display()));
    let (lo, la, al) = (col("lon")?, col("lat")?, col("alt_m")?);
    let mut out = Vec::new();
    for (i, rec) in rdr.records().enumerate() {
        let rec = rec.with_context(|| format!("{}: line {}", path.display(), i + 2))?;
        let num = |c: usize, n: &str| -> Result<f64> {
            rec.get(c)
                .unwrap_or("")
                .trim()
                .parse::<f64>()
                .with_context(|| format!("{}: line {}, field {n}: not a number", path.display(), i + 2))
        };
        out.push([num(lo, "lon")?, num(la, "lat")?, num(al, "alt_m")?]);
    }
    Ok(out)
}

pub fn predict(model_dir: &Path, history: &Path, k: usize, steps: Option<usize>, seed: u64, device: &str) -> Result<Prediction> {
    anyhow::ensure!(k >= 1, "--k must be at least 1 (the number of sampled futures)");
    let card_path = model_dir.join("model.json");
    if !card_path.is_file() {
        let what = if model_dir.join("model.bpk").is_file() && model_dir.file_name().is_some_and(|n| n == "flightbert") {
            "a FlightBERT-style model, which predict does not serve"
        } else {
            "not a trained U-Net model folder"
        };
        bail!("{}: {what} (no model.json); give a T-CFM or DDPM folder such as work/forecast/train/tcfm", model_dir.display());
    }
    let kind = crate::engine::util::parse_serde_name::<crate::engine::models::DeviceKind>("device", device)?;
    let (card, unet) = crate::engine::models::card::load::<super::stages::train::ForecastCard>(model_dir, kind, 1)?;
    let h = read_history(history)?;
    if h.len() != card.domain.history {
        bail!(
            "{}: the model takes {} history points ({} s apart), the file has {}",
            history.display(),
            card.domain.history,
            card.domain.step_s,
            h.len()
        );
    }
    let warnings = check_history(&h, &card.domain.normalisation, history)?;
    let steps = steps.unwrap_or(card.domain.sampling_steps);
    anyhow::ensure!((1..=256).contains(&steps), "--steps must be in 1..=256");
    let (model, horizon, step_s) = (card.model, card.horizon, card.domain.step_s);
    let f = TcfmForecaster::from_card(unet, card.domain, steps);
    let samples = f.forecast(&h, horizon, step_s as f64, k, seed)?;
    Ok(Prediction::new(model.name().to_string(), steps, step_s, seed, warnings, &samples))
}
