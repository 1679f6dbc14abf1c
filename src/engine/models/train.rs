//! Training of the U-Net models (T-CFM, DDPM): Adam, gradient accumulation, a real EMA of the
//! weights, validation loss, checkpoints with exact resume, and a refusal when the loss turns NaN.
//!
//! Reproducibility: every micro-batch draws its windows and noise from its own ChaCha8 stream
//! (seed, stream = step·accumulate + micro), so no RNG state needs saving and a resumed run
//! draws exactly what the uninterrupted run would have.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::{AdamConfig, GradientsAccumulator, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use burn::store::{BurnpackStore, ModuleSnapshot};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::objective::{masked_mse_host, Objective};
use super::unet::{Cond, ConditionalUnet1d, UnetConfig};
use super::DeviceKind;

/// Training windows of any domain as flat, normalised f32 arrays: the trajectory to generate
/// (N, H, F) and what it is conditioned on: a token sequence (N, T, hf), right-padded to T with
/// `lengths` valid tokens per window (empty: all T), and/or a global vector (N, G).
#[derive(Clone, Default)]
pub struct WindowSet {
    pub n: usize,
    /// Tokens per window (the longest, when they differ); 0 without a token sequence.
    pub t: usize,
    pub h: usize,
    /// Token features.
    pub hf: usize,
    /// Trajectory features per step.
    pub f: usize,
    /// Global conditioning features.
    pub g: usize,
    pub history: Vec<f32>,
    pub lengths: Vec<usize>,
    pub global: Vec<f32>,
    pub future: Vec<f32>,
    /// 1 where the trajectory is pinned (inpainting): (H·F), the same entries for every window
    /// (a plan's two ends), or (n·H·F), each window its own (an entry known for some windows
    /// only); `None`: nothing pinned.
    pub pin_mask: Option<Vec<f32>>,
}

/// A batch of [`WindowSet`] rows on the host.
pub struct HostBatch {
    pub tokens: Vec<f32>,
    pub lengths: Option<Vec<usize>>,
    pub global: Vec<f32>,
    pub future: Vec<f32>,
    /// The batch's pin mask: (H·F) shared by every row or (B·H·F) one per row, as the set's.
    pub pin: Option<Vec<f32>>,
}

/// A pinned clock channel's value at step `j` of `h`: τ = 2j/(H − 1) − 1, from −1 to 1 (a
/// domain's known channel beside the trajectory: it tells the U-Net the steps apart at t = 0).
pub fn clock_value(j: usize, h: usize) -> f32 {
    (2.0 * j as f64 / (h.max(2) - 1) as f64 - 1.0) as f32
}
/// The 99th percentile (0 for no values); reorders `v`.
pub fn quantile99(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let k = ((v.len() - 1) as f64 * 0.99).round() as usize;
    *v.select_nth_unstable_by(k, f64::total_cmp).1
}

impl WindowSet {
    /// A hash of everything the trainer feeds the network.
    pub fn fingerprint(&self) -> String {
        use sha2::{Digest, Sha256};
        let mut h = Sha256::new();
        for v in [&self.history, &self.global, &self.future] {
            for x in v.iter() {
                h.update(x.to_le_bytes());
            }
        }
        for l in &self.lengths {
            h.update((*l as u64).to_le_bytes());
        }
        match &self.pin_mask {
            // Per-window masks are hashed; a shared one keeps the text earlier fingerprints used.
            Some(m) if m.len() > self.h * self.f => {
                m.iter().for_each(|x| h.update(x.to_le_bytes()));
                h.update(format!("{} {} {} {} {} {} per-window pins", self.n, self.t, self.h, self.hf, self.f, self.g).as_bytes());
            }
            _ => h.update(format!("{} {} {} {} {} {} {:?}", self.n, self.t, self.h, self.hf, self.f, self.g, self.pin_mask).as_bytes()),
        }
        hex::encode(h.finalize())
    }

    /// The given windows' conditioning and trajectories, host-side.
    pub fn batch_host(&self, idx: &[usize]) -> HostBatch {
        let (tk, hf, g) = (self.t * self.hf, self.h * self.f, self.g);
        let mut b = HostBatch {
            tokens: Vec::with_capacity(idx.len() * tk),
            lengths: None,
            global: Vec::with_capacity(idx.len() * g),
            future: Vec::with_capacity(idx.len() * hf),
            pin: None,
        };
        for &i in idx {
            b.tokens.extend_from_slice(&self.history[i * tk..(i + 1) * tk]);
            b.global.extend_from_slice(&self.global[i * g..(i + 1) * g]);
            b.future.extend_from_slice(&self.future[i * hf..(i + 1) * hf]);
        }
        b.lengths = (!self.lengths.is_empty()).then(|| idx.iter().map(|&i| self.lengths[i]).collect());
        b.pin = self.pin_mask.as_ref().map(|m| {
            if m.len() == hf {
                m.clone()
            } else {
                idx.iter().flat_map(|&i| m[i * hf..(i + 1) * hf].iter().copied()).collect()
            }
        });
        b
    }

    /// The conditioning and trajectory tensors of the given windows, with their pin mask
    /// ((1, H, F) or (B, H, F), see [`WindowSet::pin_mask`]).
    pub fn batch(&self, idx: &[usize], device: &Device) -> (Cond, Tensor<3>, Option<Tensor<3>>) {
        let HostBatch { tokens, lengths, global, future, pin } = self.batch_host(idx);
        let pin = pin.map(|m| {
            let rows = m.len() / (self.h * self.f).max(1);
            Tensor::from_data(TensorData::new(m, [rows, self.h, self.f]), device)
        });
        let cond = Cond {
            tokens: (self.t * self.hf > 0).then(|| Tensor::from_data(TensorData::new(tokens, [idx.len(), self.t, self.hf]), device)),
            lengths,
            global: (self.g > 0).then(|| Tensor::from_data(TensorData::new(global, [idx.len(), self.g]), device)),
        };
        (cond, Tensor::from_data(TensorData::new(future, [idx.len(), self.h, self.f]), device), pin)
    }
}

/// The learning-rate schedule (serde names as in the config files; an unknown name is an error).
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum LrSchedule {
    /// The reference's.
    #[default]
    Constant,
    /// From `lr` down to lr/10 at the last step: settles a short training instead of leaving it
    /// at full step size.
    Cosine,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Optimiser steps.
    pub steps: usize,
    pub batch_size: usize,
    /// Micro-batches per optimiser step (each loss divided by this).
    pub accumulate: usize,
    pub lr: f64,
    pub lr_schedule: LrSchedule,
    /// EMA decay of the weights; the EMA copy is what evaluation uses. 0 disables it.
    pub ema_decay: f64,
    /// Steps before the EMA starts (until then it copies the weights).
    pub ema_start: usize,
    pub val_every: usize,
    /// Windows of the validation loss (a fixed draw, so curves are comparable).
    pub val_windows: usize,
    pub checkpoint_every: usize,
    pub seed: u64,
    /// Stop when this many validations in a row have not lowered the best validation loss by
    /// 0.1 % (`steps` is then the most it trains); 0: train all `steps`. The weights kept are
    /// the EMA's at the stop.
    #[serde(default, skip_serializing_if = "crate::engine::util::is_zero")]
    pub patience: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            steps: 300,
            batch_size: 32,
            accumulate: 2,
            lr: 2e-4,
            lr_schedule: LrSchedule::Constant,
            ema_decay: 0.995,
            ema_start: 50,
            val_every: 50,
            val_windows: 256,
            checkpoint_every: 100,
            seed: 0,
            patience: 0,
        }
    }
}

/// The index of the best of a series of validation losses: the last one that lowered the best
/// before it by at least 0.1 % (the first counts as such); None for an empty series.
pub fn best_validation(vals: &[f64]) -> Option<usize> {
    let mut best = (0, *vals.first()?);
    for (i, &v) in vals.iter().enumerate().skip(1) {
        if v < best.1 * (1.0 - 1e-3) {
            best = (i, v);
        }
    }
    Some(best.0)
}

/// How many validations have come since the best one ([`best_validation`]): what patience counts.
pub fn since_best_validation(vals: &[f64]) -> Option<usize> {
    best_validation(vals).map(|b| vals.len() - 1 - b)
}

impl TrainConfig {
    /// Whether the validation losses so far say to stop (see [`TrainConfig::patience`]).
    pub fn plateaued(&self, curve: &[LossPoint]) -> bool {
        if self.patience == 0 {
            return false;
        }
        let vals: Vec<f64> = curve.iter().filter_map(|p| p.val).collect();
        since_best_validation(&vals).is_some_and(|n| n >= self.patience)
    }

    /// The learning rate of optimiser step `step` (0-based).
    pub fn lr_at(&self, step: usize) -> f64 {
        match self.lr_schedule {
            LrSchedule::Constant => self.lr,
            LrSchedule::Cosine => {
                let p = step as f64 / (self.steps.max(2) - 1) as f64;
                self.lr * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * p.min(1.0)).cos()))
            }
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LossPoint {
    pub step: usize,
    pub train: f64,
    pub val: Option<f64>,
    /// The validation loss with every window at the one-step start time ([`Objective::at_start`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_start: Option<f64>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct TrainState {
    step: usize,
    curve: Vec<LossPoint>,
    config: TrainConfig,
    unet: UnetConfig,
    objective: String,
    /// [`Objective::settings`]; empty in states written before it was kept, which are never
    /// resumed (what they were trained with is unknown).
    #[serde(default)]
    objective_settings: String,
    /// Hash of the training windows as the network sees them: a checkpoint of other data (or
    /// of another target transform) is never resumed.
    #[serde(default)]
    data: String,
    /// Which training path wrote the optimiser state (its files differ).
    #[serde(default)]
    path: TrainPath,
}

/// burn's autodiff (GPU devices, and every state written before the fused path existed) or the
/// fused CPU path ([`crate::engine::models::unet::FusedUnet`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrainPath {
    #[default]
    Burn,
    Fused,
}

impl TrainPath {
    /// The fused path where it runs (the CPU), burn's elsewhere.
    pub fn for_device(device: DeviceKind) -> Self {
        if device.fused() {
            TrainPath::Fused
        } else {
            TrainPath::Burn
        }
    }
}

/// A trained model: the weights to evaluate (EMA when enabled) and the loss curve.
pub struct Trained {
    pub net: ConditionalUnet1d,
    pub curve: Vec<LossPoint>,
    pub resumed_from: Option<usize>,
}

impl Trained {
    /// Optimiser steps the weights have had (fewer than configured after an early stop).
    pub fn steps(&self) -> usize {
        self.curve.last().map_or(0, |p| p.step)
    }
}

fn stream_rng(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(stream);
    r
}

/// Flattened copies of a module's float parameters, in visit order.
struct Collect(Vec<Tensor<1>>);
impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let v = param.val();
        let n = v.shape().num_elements();
        self.0.push(v.reshape([n]));
    }
}

/// ema ← decay·ema + (1 − decay)·current, parameter by parameter in visit order.
struct EmaUpdate {
    current: std::vec::IntoIter<Tensor<1>>,
    decay: f64,
}
impl ModuleMapper for EmaUpdate {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let cur = self.current.next().expect("same module structure");
        let decay = self.decay;
        param.map(|e| {
            let (shape, device) = (e.shape(), e.device());
            e * decay + cur.to_device(&device).reshape(shape) * (1.0 - decay)
        })
    }
}

fn ema_update(ema: ConditionalUnet1d, current: &ConditionalUnet1d, decay: f64) -> ConditionalUnet1d {
    let mut c = Collect(Vec::new());
    current.valid().visit(&mut c);
    ema.map(&mut EmaUpdate { current: c.0.into_iter(), decay })
}

fn save_module(net: &ConditionalUnet1d, path: &Path) -> Result<()> {
    let tmp = path.with_extension("bpk.tmp");
    let mut store = BurnpackStore::from_file(&tmp).auto_extension(false).overwrite(true);
    net.save_into(&mut store).map_err(|e| anyhow::anyhow!("saving {}: {e:?}", path.display()))?;
    std::fs::rename(&tmp, path)?;
    Ok(())
}

pub fn load_module(net: &mut ConditionalUnet1d, path: &Path) -> Result<()> {
    let mut store = BurnpackStore::from_file(path).auto_extension(false);
    net.load_from(&mut store).map_err(|e| anyhow::anyhow!("loading {}: {e:?}", path.display()))?;
    Ok(())
}

/// Validation loss on a fixed draw of validation windows and noise.
pub fn validation_loss(obj: &dyn Objective, net: &ConditionalUnet1d, val: &WindowSet, cfg: &TrainConfig, device: &Device) -> Option<f64> {
    if val.n == 0 {
        return None;
    }
    let mut rng = stream_rng(cfg.seed, u64::MAX);
    let n = cfg.val_windows.min(val.n).max(1);
    let idx: Vec<usize> = (0..n).map(|i| i * val.n / n).collect();
    let mut total = 0.0;
    let mut count = 0.0;
    for chunk in idx.chunks(cfg.batch_size.max(1)) {
        let (c, f, pin) = val.batch(chunk, device);
        let l = obj.loss(net, f, &c, pin.as_ref(), &mut rng).into_scalar::<f32>() as f64;
        total += l * chunk.len() as f64;
        count += chunk.len() as f64;
    }
    Some(total / count)
}

/// Trains (or resumes from `dir`) until `cfg.steps`, checkpointing into `dir`, on `path`
/// ([`TrainPath::for_device`]: the fused path on the CPU, burn's autodiff elsewhere). Both draw
/// the same windows, noise and times for a seed; their weights differ by float rounding.
#[allow(clippy::too_many_arguments)]
pub fn train(
    obj: &dyn Objective,
    unet: &UnetConfig,
    cfg: &TrainConfig,
    train_set: &WindowSet,
    val_set: &WindowSet,
    device: DeviceKind,
    path: TrainPath,
    dir: &Path,
    show_progress: bool,
) -> Result<Trained> {
    anyhow::ensure!(train_set.n > 0, "no training windows");
    anyhow::ensure!(
        path == TrainPath::Burn || device.fused(),
        "the fused training path runs on the CPU (flex) only, not on {}",
        device.name()
    );
    std::fs::create_dir_all(dir)?;
    let device = device.device()?;
    let run = Run { obj, unet, cfg, train_set, val_set, device: &device, dir, data: train_set.fingerprint(), path };
    let resume = run.resumable()?;
    let start = resume.as_ref().map_or(0, |s| s.step);
    let pb = (show_progress && start < cfg.steps).then(|| crate::engine::util::progress((cfg.steps - start) as u64, obj.name()));
    let out = match path {
        TrainPath::Burn => run.burn(resume, pb.as_ref()),
        TrainPath::Fused => run.fused(resume, pb.as_ref()),
    };
    if let Some(pb) = pb {
        pb.finish_and_clear();
    }
    out
}

/// One training run's fixed inputs.
struct Run<'a> {
    obj: &'a dyn Objective,
    unet: &'a UnetConfig,
    cfg: &'a TrainConfig,
    train_set: &'a WindowSet,
    val_set: &'a WindowSet,
    device: &'a Device,
    dir: &'a Path,
    data: String,
    path: TrainPath,
}

impl Run<'_> {
    /// The saved state in `dir` if it continues this very run.
    fn resumable(&self) -> Result<Option<TrainState>> {
        let state_path = self.dir.join("state.json");
        let Ok(text) = std::fs::read_to_string(&state_path) else { return Ok(None) };
        let st: TrainState = serde_json::from_str(&text).with_context(|| format!("reading {}", state_path.display()))?;
        let cfg = self.cfg;
        // More steps may continue a constant-rate run; a cosine schedule depends on the total.
        let steps_ok = st.config.steps == cfg.steps || cfg.lr_schedule == LrSchedule::Constant;
        // A longer patience continues an early-stopped run exactly: the stop saved its whole
        // state, the draws are per step, and a run that waits longer stops at the same step or
        // later. A shorter one would have stopped earlier, so it trains afresh.
        let waits = |p: usize| if p == 0 { usize::MAX } else { p };
        let patience_ok = waits(cfg.patience) >= waits(st.config.patience);
        let same = steps_ok
            && patience_ok
            && st.unet == *self.unet
            && st.objective == self.obj.name()
            && st.objective_settings == self.obj.settings()
            && st.data == self.data
            && st.path == self.path
            && TrainConfig { steps: cfg.steps, patience: cfg.patience, ..st.config.clone() } == *cfg;
        Ok((same && st.step <= cfg.steps).then_some(st))
    }

    /// The validation loss, and the same at the one-step start time.
    fn validation(&self, net: &ConditionalUnet1d) -> Option<(f64, f64)> {
        let at = validation_loss(self.obj, net, self.val_set, self.cfg, self.device)?;
        Some((at, validation_loss(self.obj.at_start().as_ref(), net, self.val_set, self.cfg, self.device)?))
    }

    fn save_state(&self, step: usize, curve: &[LossPoint]) -> Result<()> {
        let st = TrainState {
            step,
            curve: curve.to_vec(),
            config: self.cfg.clone(),
            unet: self.unet.clone(),
            objective: self.obj.name().into(),
            objective_settings: self.obj.settings(),
            data: self.data.clone(),
            path: self.path,
        };
        crate::engine::util::write_json_atomic(&self.dir.join("state.json"), &st)
    }

    fn rng(&self, step: usize, micro: usize) -> ChaCha8Rng {
        stream_rng(self.cfg.seed, (step * self.cfg.accumulate.max(1) + micro) as u64)
    }

    fn due(every: usize, done: usize, last: usize) -> bool {
        every > 0 && (done % every == 0 || done == last)
    }

    fn record(&self, curve: &mut Vec<LossPoint>, done: usize, loss: f64, val: Option<(f64, f64)>, pb: Option<&indicatif::ProgressBar>) {
        let (val, val_start) = val.unzip();
        curve.push(LossPoint { step: done, train: loss, val, val_start });
        if let Some(pb) = pb {
            pb.inc(1);
            pb.set_message(format!("loss {loss:.4}{}", val.map(|v| format!(" val {v:.4}")).unwrap_or_default()));
        }
    }

    fn finite(&self, value: f64, step: usize) -> Result<()> {
        if !value.is_finite() {
            bail!("{} training loss became {value} at step {step}: refusing to continue (lower the learning rate?)", self.obj.name());
        }
        Ok(())
    }

    fn burn(&self, resume: Option<TrainState>, pb: Option<&indicatif::ProgressBar>) -> Result<Trained> {
        let (obj, cfg, dir) = (self.obj, self.cfg, self.dir);
        let ad = self.device.clone().autodiff();
        let mut net = ConditionalUnet1d::new_seeded(self.unet, &ad, cfg.seed);
        let mut ema = net.valid();
        let mut optim: ModuleOptimizer = AdamConfig::new().with_epsilon(1e-8).init();
        let (mut start, mut curve, mut resumed_from) = (0, Vec::new(), None);
        if let Some(st) = resume {
            load_module(&mut net, &dir.join("model.bpk"))?;
            load_module(&mut ema, &dir.join("ema.bpk"))?;
            let rec =
                burn::optim::OptimizerRecord::load(dir.join("optim.bpk")).map_err(|e| anyhow::anyhow!("loading optimiser state: {e:?}"))?;
            optim = optim.load_record(rec);
            (start, curve, resumed_from) = (st.step, st.curve, Some(st.step));
        }
        let checkpoint =
            |net: &ConditionalUnet1d, ema: &ConditionalUnet1d, optim: &ModuleOptimizer, step: usize, curve: &[LossPoint]| -> Result<()> {
                save_module(net, &dir.join("model.bpk"))?;
                save_module(ema, &dir.join("ema.bpk"))?;
                let tmp = dir.join("optim.bpk.tmp");
                optim.to_record().save(&tmp).map_err(|e| anyhow::anyhow!("saving optimiser state: {e:?}"))?;
                std::fs::rename(&tmp, dir.join("optim.bpk"))?;
                self.save_state(step, curve)
            };
        // A run resumed after its early stop trains no further.
        let last = if cfg.plateaued(&curve) { start } else { cfg.steps };
        for step in start..last {
            let mut acc = GradientsAccumulator::new();
            let mut step_loss = 0.0;
            for micro in 0..cfg.accumulate.max(1) {
                let mut rng = self.rng(step, micro);
                let idx: Vec<usize> = (0..cfg.batch_size).map(|_| rng.random_range(0..self.train_set.n)).collect();
                let (c, f, pin) = self.train_set.batch(&idx, &ad);
                let loss = obj.loss(&net, f, &c, pin.as_ref(), &mut rng) / cfg.accumulate.max(1) as f64;
                let value = loss.clone().into_scalar::<f32>() as f64;
                self.finite(value, step)?;
                step_loss += value;
                let grads = GradientsParams::from_grads(loss.backward(), &net);
                acc.accumulate(&net, grads);
            }
            net = optim.step(cfg.lr_at(step), net, acc.grads());
            ema = if cfg.ema_decay > 0.0 && step + 1 > cfg.ema_start { ema_update(ema, &net, cfg.ema_decay) } else { net.valid() };
            let done = step + 1;
            let val = Self::due(cfg.val_every, done, cfg.steps).then(|| self.validation(&ema)).flatten();
            self.record(&mut curve, done, step_loss, val, pb);
            // Only a new validation can change the verdict.
            let stop = val.is_some() && cfg.plateaued(&curve);
            if Self::due(cfg.checkpoint_every, done, cfg.steps) || stop {
                checkpoint(&net, &ema, &optim, done, &curve)?;
            }
            if stop {
                break;
            }
        }
        if cfg.steps == start && resumed_from.is_none() {
            checkpoint(&net, &ema, &optim, start, &curve)?;
        }
        Ok(Trained { net: if cfg.ema_decay > 0.0 { ema } else { net.valid() }, curve, resumed_from })
    }

    /// One step's gradient and loss on the fused path: `accumulate` micro-batches, each drawn
    /// from its own seeded stream, their gradients summed (each loss scaled by 1/accumulate).
    fn fused_gradient(&self, fused: &crate::engine::models::unet::FusedUnet, step: usize, n_params: usize) -> Result<(Vec<f32>, f64)> {
        use crate::engine::models::unet::Batch;
        let (cfg, ws) = (self.cfg, self.train_set);
        let mut grads = vec![0f32; n_params];
        let mut step_loss = 0.0;
        let micro_n = cfg.accumulate.max(1);
        for micro in 0..micro_n {
            let mut rng = self.rng(step, micro);
            let idx: Vec<usize> = (0..cfg.batch_size).map(|_| rng.random_range(0..ws.n)).collect();
            let hb = ws.batch_host(&idx);
            let d = self.obj.draw(&hb.future, [idx.len(), ws.h, ws.f], hb.pin.as_deref(), &mut rng);
            let batch = Batch {
                t: &d.t,
                x: &d.xt,
                h: ws.h,
                tokens: &hb.tokens,
                n_tokens: ws.t,
                lengths: hb.lengths.as_deref(),
                global: &hb.global,
            };
            let scale = 1.0 / micro_n as f32;
            let value = std::cell::Cell::new(0.0);
            let (_, g) = fused.forward_backward(&batch, |out| {
                let (loss, dout) = masked_mse_host(out, &d.target, hb.pin.as_deref(), scale);
                value.set(loss);
                dout
            });
            let value = value.get();
            self.finite(value, step)?;
            step_loss += value;
            grads.iter_mut().zip(&g).for_each(|(a, v)| *a += v);
        }
        Ok((grads, step_loss))
    }

    fn fused(&self, resume: Option<TrainState>, pb: Option<&indicatif::ProgressBar>) -> Result<Trained> {
        use crate::engine::models::unet::{Adam, FlatParams, FusedUnet};
        let (cfg, dir) = (self.cfg, self.dir);
        let mut template = ConditionalUnet1d::new_seeded(self.unet, self.device, cfg.seed);
        let (mut start, mut curve, mut resumed_from) = (0, Vec::new(), None);
        let mut ema_net = template.clone();
        let mut adam = None;
        if let Some(st) = resume {
            load_module(&mut template, &dir.join("model.bpk"))?;
            load_module(&mut ema_net, &dir.join("ema.bpk"))?;
            let file = dir.join("adam.bin");
            let bytes = std::fs::read(&file).with_context(|| format!("reading {}", file.display()))?;
            adam = Some(
                Adam::from_bytes(&bytes)
                    .with_context(|| format!("{}: not an optimiser state (truncated or of another version)", file.display()))?,
            );
            (start, curve, resumed_from) = (st.step, st.curve, Some(st.step));
        }
        let flat = FlatParams::of(&template);
        let mut fused = FusedUnet::new(&template, &flat);
        let mut params = flat.values;
        let mut ema = FlatParams::of(&ema_net).values;
        let mut adam = adam.unwrap_or_else(|| Adam::new(params.len(), 1e-8));
        anyhow::ensure!(adam.m.len() == params.len(), "{}: the optimiser state of another network", dir.join("adam.bin").display());
        let to_net = |values: &[f32]| FlatParams::write_into(values, template.clone());
        let checkpoint = |params: &[f32], ema: &[f32], adam: &Adam, step: usize, curve: &[LossPoint]| -> Result<()> {
            save_module(&to_net(params), &dir.join("model.bpk"))?;
            save_module(&to_net(ema), &dir.join("ema.bpk"))?;
            crate::engine::util::write_bytes_atomic(&dir.join("adam.bin"), &adam.to_bytes())?;
            self.save_state(step, curve)
        };
        // A run resumed after its early stop trains no further.
        let last = if cfg.plateaued(&curve) { start } else { cfg.steps };
        for step in start..last {
            fused.load(&params);
            let (grads, step_loss) = self.fused_gradient(&fused, step, params.len())?;
            adam.update(&mut params, &grads, cfg.lr_at(step) as f32);
            if cfg.ema_decay > 0.0 && step + 1 > cfg.ema_start {
                let d = cfg.ema_decay as f32;
                ema.iter_mut().zip(&params).for_each(|(e, p)| *e = *e * d + p * (1.0 - d));
            } else {
                ema.copy_from_slice(&params);
            }
            let done = step + 1;
            let val = Self::due(cfg.val_every, done, cfg.steps).then(|| self.validation(&to_net(&ema))).flatten();
            self.record(&mut curve, done, step_loss, val, pb);
            // Only a new validation can change the verdict.
            let stop = val.is_some() && cfg.plateaued(&curve);
            if Self::due(cfg.checkpoint_every, done, cfg.steps) || stop {
                checkpoint(&params, &ema, &adam, done, &curve)?;
            }
            if stop {
                break;
            }
        }
        if cfg.steps == start && resumed_from.is_none() {
            checkpoint(&params, &ema, &adam, start, &curve)?;
        }
        Ok(Trained { net: to_net(if cfg.ema_decay > 0.0 { &ema } else { &params }), curve, resumed_from })
    }
}

pub fn model_path(dir: &Path) -> PathBuf {
    dir.join("ema.bpk")
}

/// One model for [`train_models`]: its objective, network, schedule, data and folder.
pub struct TrainJob<'a> {
    pub obj: &'a dyn Objective,
    pub unet: &'a UnetConfig,
    pub cfg: &'a TrainConfig,
    pub train_set: &'a WindowSet,
    pub val_set: &'a WindowSet,
    pub dir: PathBuf,
    /// Printed before the model's name in its summary line (the domain's dataset; may be empty).
    pub label: String,
}

/// Trains independent models (checkpoints and `curve.json` in each `dir`) on the device's
/// path and prints each one's final train and validation loss, in job order. On the fused CPU
/// path with two or more cores they train side by side in one shared pool (the fused step
/// splits its batch into a fixed number of parts, so this is faster but not different: the
/// weights equal those of training one after the other, tested); burn's path trains them one
/// after the other.
pub fn train_models(jobs: &[TrainJob<'_>], device: DeviceKind, progress: bool) -> Result<Vec<Trained>> {
    let side_by_side = device.fused() && jobs.len() > 1 && rayon::current_num_threads() >= 2;
    train_jobs(jobs, device, progress, side_by_side)
}

/// [`train_models`] with the choice made by the caller (`side_by_side` needs the fused path).
pub fn train_jobs(jobs: &[TrainJob<'_>], device: DeviceKind, progress: bool, side_by_side: bool) -> Result<Vec<Trained>> {
    let one = |j: &TrainJob<'_>| -> Result<(Trained, f64)> {
        let t0 = std::time::Instant::now();
        let trained = train(j.obj, j.unet, j.cfg, j.train_set, j.val_set, device, TrainPath::for_device(device), &j.dir, progress)?;
        crate::engine::util::write_json_atomic(&j.dir.join("curve.json"), &trained.curve)?;
        Ok((trained, t0.elapsed().as_secs_f64()))
    };
    let say = |j: &TrainJob<'_>, (trained, secs): &(Trained, f64)| {
        if let Some(last) = trained.curve.last() {
            let val = trained.curve.iter().rev().find_map(|p| Some((p.val?, p.val_start)));
            let label = if j.label.is_empty() { String::new() } else { format!("{} ", j.label) };
            let val = val.map(|(v, start)| {
                format!(", validation loss {v:.4}{}", start.map(|v| format!(" ({v:.4} at the one-step start)")).unwrap_or_default())
            });
            println!("train: {label}{} final loss {:.4}{} in {secs:.0} s", j.obj.name(), last.train, val.unwrap_or_default());
        }
    };
    let mut out = Vec::with_capacity(jobs.len());
    if !side_by_side {
        for j in jobs {
            let r = one(j)?;
            say(j, &r);
            out.push(r.0);
        }
        return Ok(out);
    }
    // One pool for all jobs, not a pool per job: rayon's work stealing keeps each job's parts
    // mostly on its own thread while they all run, and hands a finished job's cores to the
    // others (with patience, one model often stops thousands of steps before the other).
    use rayon::prelude::*;
    let results: Vec<Result<(Trained, f64)>> = jobs
        .par_iter()
        .with_max_len(1)
        .map(|j| {
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| one(j)))
                .unwrap_or_else(|_| Err(anyhow::anyhow!("training {} panicked", j.obj.name())))
        })
        .collect();
    for (j, r) in jobs.iter().zip(results) {
        let r = r?;
        say(j, &r);
        out.push(r.0);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patience_counts_validations_since_the_last_real_improvement() {
        let curve: Vec<LossPoint> = [1.0, 0.9, 0.8995, 0.9, 0.91]
            .iter()
            .enumerate()
            .flat_map(|(i, &v)| {
                [
                    LossPoint { step: 2 * i + 1, train: v, val: None, val_start: None },
                    LossPoint { step: 2 * i + 2, train: v, val: Some(v), val_start: None },
                ]
            })
            .collect();
        let cfg = |patience| TrainConfig { patience, ..TrainConfig::default() };
        // 0.8995 is not 0.1 % below 0.9: the best stays three validations back.
        assert!(cfg(3).plateaued(&curve) && !cfg(4).plateaued(&curve) && !cfg(0).plateaued(&curve));
        assert!(!cfg(3).plateaued(&curve[..6]), "still improving");
    }

    #[test]
    fn cosine_schedule_runs_from_lr_down_to_a_tenth_and_unknown_ones_are_refused() {
        let cfg = TrainConfig { steps: 101, lr: 1e-3, lr_schedule: LrSchedule::Cosine, ..TrainConfig::default() };
        let lrs: Vec<f64> = (0..cfg.steps).map(|s| cfg.lr_at(s)).collect();
        assert!((lrs[0] - 1e-3).abs() < 1e-12 && (lrs[100] - 1e-4).abs() < 1e-12);
        assert!((lrs[50] - 5.5e-4).abs() < 1e-12, "half way: the mean of both ends");
        assert!(lrs.windows(2).all(|w| w[1] <= w[0]));
        let constant = TrainConfig { lr_schedule: LrSchedule::Constant, ..cfg.clone() };
        assert!((0..101).all(|s| constant.lr_at(s) == 1e-3));
        let err = toml::from_str::<TrainConfig>("lr_schedule = \"linear\"").unwrap_err().to_string();
        assert!(err.contains("linear") && err.contains("cosine"), "an unknown schedule is refused, naming the known ones: {err}");
    }
}
