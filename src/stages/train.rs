//! Train: `window/train.parquet` (+ val) → `train/{tcfm,ddpm}/{model,ema,optim}.bpk`, `state.json`
//! (step, loss curve, configs). An interrupted training resumes from its last checkpoint.

use std::path::Path;

use anyhow::{Context, Result};

use super::window::{read_windows, WindowMetadata};
use super::StageSummary;
use crate::models::tcfm::ModelsConfig;
use crate::models::train::{train, unet_for, TargetTransform, WindowSet};
use crate::models::Generative;

pub fn metadata(window_dir: &Path) -> Result<WindowMetadata> {
    let p = window_dir.join("metadata.json");
    serde_json::from_str(&std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?)
        .with_context(|| format!("parsing {}", p.display()))
}

/// A trained model's description, beside its weights.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct ModelCard {
    pub model: Generative,
    pub unet: crate::models::unet::UnetConfig,
    pub normalisation: crate::stages::window::Normalisation,
    pub target: TargetTransform,
    pub ddpm_timesteps: usize,
    /// Absent in cards written before the option existed: those models predict velocity.
    #[serde(default)]
    pub cfm_prediction: crate::models::cfm::CfmPrediction,
    pub sampling_steps: usize,
    pub history: usize,
    pub future: usize,
    pub step_s: i64,
}

pub fn run(window_dir: &Path, cfg: &ModelsConfig, out_dir: &Path, show_progress: bool) -> Result<StageSummary> {
    let t0 = std::time::Instant::now();
    let mut s = StageSummary::new("train");
    let meta = metadata(window_dir)?;
    let norm = meta.normalisation.context("no normalisation: the train split is empty, nothing to train on")?;
    let train_w = read_windows(&window_dir.join("train.parquet"))?;
    let val_w = read_windows(&window_dir.join("val.parquet"))?;
    let device = cfg.device.device()?;
    let target = TargetTransform::of(cfg.target, &train_w, &norm);
    let (ts, vs) = (WindowSet::with_target(&train_w, &norm, &target), WindowSet::with_target(&val_w, &norm, &target));
    let unet = unet_for(&cfg.unet, &target);
    s.rows_in = ts.n as u64;
    // The FlightBERT-style baseline learns from the raw windows (its own binary encoding).
    {
        let fb_dir = out_dir.join("flightbert");
        std::fs::create_dir_all(&fb_dir)?;
        let hist: Vec<Vec<[f64; 3]>> = train_w.iter().map(|w| w.history.clone()).collect();
        let fut: Vec<Vec<[f64; 3]>> = train_w.iter().map(|w| w.future.clone()).collect();
        let (fb, curve) = crate::models::flightbert::train_flightbert(&cfg.flightbert, &hist, &fut, meta.step_s as f64, &device)?;
        let mut store = burn::store::BurnpackStore::from_file(fb_dir.join("model.bpk")).auto_extension(false).overwrite(true);
        use burn::store::ModuleSnapshot;
        fb.net.save_into(&mut store).map_err(|e| anyhow::anyhow!("saving flightbert: {e:?}"))?;
        crate::util::write_json_atomic(&fb_dir.join("curve.json"), &curve)?;
        if let Some(l) = curve.last() {
            println!("train: flightbert final loss {l:.4}");
        }
        s.add("flightbert_steps", cfg.flightbert.steps as u64);
    }
    for model in Generative::ALL {
        let name = model.name();
        let obj = model.objective(cfg.sigma, cfg.ddpm_timesteps, cfg.cfm_prediction);
        let dir = out_dir.join(name);
        std::fs::create_dir_all(&dir)?;
        crate::util::write_json_atomic(&dir.join("target.json"), &target)?;
        // Everything `pipeline predict --model <dir>` needs besides the weights.
        let card = ModelCard {
            model,
            unet: unet.clone(),
            normalisation: norm.clone(),
            target: target.clone(),
            ddpm_timesteps: cfg.ddpm_timesteps,
            cfm_prediction: cfg.cfm_prediction,
            sampling_steps: cfg.sampling_steps_of(model),
            history: meta.history,
            future: meta.future,
            step_s: meta.step_s,
        };
        crate::util::write_json_atomic(&dir.join("model.json"), &card)?;
        let trained = train(obj.as_ref(), &unet, &cfg.train, &ts, &vs, cfg.device, crate::models::train::TrainPath::for_device(cfg.device), &dir, show_progress)?;
        s.add(&format!("{name}_steps"), trained.steps() as u64);
        if let Some(from) = trained.resumed_from {
            s.add(&format!("{name}_resumed_from_step"), from as u64);
        }
        if let Some(last) = trained.curve.last() {
            let val = trained.curve.iter().rev().find_map(|p| p.val);
            println!("train: {name} final loss {:.4}{}", last.train, val.map(|v| format!(", validation loss {v:.4}")).unwrap_or_default());
        }
        crate::util::write_json_atomic(&dir.join("curve.json"), &trained.curve)?;
        s.rows_out += trained.curve.len() as u64;
    }
    s.seconds = t0.elapsed().as_secs_f64();
    Ok(s)
}
