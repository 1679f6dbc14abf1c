//! `pipeline predict`: K sampled futures for one history from a trained model folder.

use std::path::Path;

use anyhow::{bail, Context, Result};
use serde::Serialize;

use crate::models::tcfm::TcfmForecaster;
use crate::models::train::{load_module, model_path};
use crate::models::unet::ConditionalUnet1d;
use crate::models::{Forecaster, Pos};
use crate::stages::train::ModelCard;

#[derive(Serialize)]
pub struct Prediction {
    pub model: String,
    pub sampling_steps: usize,
    pub step_s: i64,
    pub k: usize,
    /// samples[s][j] = [lon deg, lat deg, alt m], j = 0 one step after the last history point.
    pub samples: Vec<Vec<Pos>>,
}

/// Reads a history as CSV (header with lon, lat, alt_m) or JSON ({"history": [[lon, lat, alt_m], ...]}).
pub fn read_history(path: &Path) -> Result<Vec<Pos>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    if path.extension().is_some_and(|e| e == "json") {
        #[derive(serde::Deserialize)]
        struct H {
            history: Vec<Pos>,
        }
        let h: H = serde_json::from_str(&text).with_context(|| format!("{}: expected {{\"history\": [[lon, lat, alt_m], ...]}}", path.display()))?;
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
            rec.get(c).unwrap_or("").trim().parse::<f64>().with_context(|| format!("{}: line {}, field {n}: not a number", path.display(), i + 2))
        };
        out.push([num(lo, "lon")?, num(la, "lat")?, num(al, "alt_m")?]);
    }
    Ok(out)
}

pub fn predict(model_dir: &Path, history: &Path, k: usize, steps: Option<usize>, seed: u64, device: &str) -> Result<Prediction> {
    let card_path = model_dir.join("model.json");
    let card: ModelCard = serde_json::from_str(&std::fs::read_to_string(&card_path).with_context(|| format!("reading {}", card_path.display()))?)
        .with_context(|| format!("parsing {}", card_path.display()))?;
    let h = read_history(history)?;
    if h.len() != card.history {
        bail!("{}: the model takes {} history points ({} s apart), the file has {}", history.display(), card.history, card.step_s, h.len());
    }
    let kind = crate::util::parse_serde_name::<crate::models::DeviceKind>("device", device)?;
    let device = kind.device()?;
    let mut net = ConditionalUnet1d::new_seeded(&card.unet, &device, 0);
    load_module(&mut net, &model_path(model_dir))?;
    let sampler = card.model.sampler(card.ddpm_timesteps, card.cfm_prediction);
    let steps = steps.unwrap_or(card.sampling_steps);
    anyhow::ensure!((1..=256).contains(&steps), "--steps must be in 1..=256");
    let f = TcfmForecaster::new(sampler, net, card.normalisation.clone(), card.target.clone(), steps, 1, kind, device);
    let samples = f.forecast(&h, card.future, card.step_s as f64, k.max(1), seed);
    Ok(Prediction { model: card.model.name().to_string(), sampling_steps: steps, step_s: card.step_s, k: k.max(1), samples })
}
