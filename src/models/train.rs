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

use super::cfm::{masked_mse, tensor3};
use super::unet::{Cond, ConditionalUnet1d, UnetConfig};
use super::DeviceKind;
use crate::stages::window::{Normalisation, Window};

/// Training windows of any domain as flat, normalised f32 arrays: the trajectory to generate
/// (N, H, F) and what it is conditioned on: a token sequence (N, T, hf), right-padded to T with
/// `lengths` valid tokens per window (empty: all T), and/or a global vector (N, G).
#[derive(Clone, Default)]
pub struct WindowSet {
    pub n: usize,
    /// Tokens per window (the longest, when they differ); 0 without a token sequence.
    pub t: usize,
    pub h: usize,
    /// Token features (aircraft: see [`TargetTransform::history_features`]).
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
    /// (planning's start and goal), or (n·H·F), each window its own (tracking: the position at
    /// the start when a detection reports it); `None`: nothing pinned.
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

/// `models.target` of the aircraft pipeline (serde names as in the config files; an unknown
/// name is an error): see [`TargetTransform`].
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum TargetKind {
    /// The reference: normalised positions.
    Absolute,
    /// Displacement from the last history point, scaled per step.
    Relative,
    /// Displacement from the constant-velocity extrapolation of the last history points.
    Residual,
    /// Each step's displacement from the step before (the first from the last history point),
    /// scaled per step: a sample's positions are the running sum, so the network's per-step
    /// error lands on the velocity instead of on the position.
    Increments,
    /// `increments` for longitude and latitude, `relative` for the altitude (where the
    /// samples' steps never left the envelope and increments cost accuracy): the quick and
    /// standard profiles' (README).
    #[default]
    IncrementsPosition,
}

/// A known channel beside the future's features, pinned at every step (`models.clock`): with
/// `step`, each future step carries τ = 2j/(H − 1) − 1. At t = 0 the U-Net's input is pure noise
/// and its conditioning (FiLM) is the same at every step, so without it the network tells step
/// j from step j′ only through the zero padding at the window's edges (planning measured what
/// that costs, ARCHITECTURE.md).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FutureClock {
    /// The reference: the future's features only.
    #[default]
    None,
    Step,
}

/// A pinned clock channel's value at step `j` of `h`: τ = 2j/(H − 1) − 1, from −1 to 1 (the
/// forecast's `FutureClock` and planning's plan context).
pub fn clock_value(j: usize, h: usize) -> f32 {
    (2.0 * j as f64 / (h.max(2) - 1) as f64 - 1.0) as f32
}

/// What the generative models learn to produce from the normalised future.
/// `absolute` is the reference (normalised positions); `relative` is the displacement from the
/// last history point, divided per future step and feature by `scale` (the 99th percentile of
/// the displacement seen in train at that step), which leaves the network only the motion to learn
/// and gives the near steps the same resolution as the far ones.
///
/// With `relative`, the history encoder also sees each history point's displacement from the
/// last one (divided by `history_scale`, the 99th percentile of the oldest point's) beside its
/// normalised position: in positions normalised over the whole region, 30 s of flight is
/// ~0.01, so the speed and heading the forecast hinges on would otherwise be a faint signal.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TargetTransform {
    pub relative: bool,
    /// scale[j][f]; empty for `absolute`.
    pub scale: Vec<[f64; 3]>,
    /// Per feature; empty: the history is given as normalised positions only (the reference).
    #[serde(default)]
    pub history_scale: Vec<f64>,
    /// 0: displacements are from the last history point. n > 0 (`residual`): from its
    /// constant-velocity extrapolation, the velocity taken over the last n history steps, so the
    /// network learns only how the flight departs from straight, steady motion.
    #[serde(default)]
    pub velocity_steps: usize,
    /// Targets written before the clock existed have none.
    #[serde(default)]
    pub clock: FutureClock,
    /// `increments`: step j is measured from step j − 1 (from the last history point for j = 0).
    #[serde(default)]
    pub increments: bool,
    /// With `increments`: the altitude is measured from the last history point (`increments_position`).
    #[serde(default)]
    pub altitude_relative: bool,
    /// `models.altitude_knee_ft` in normalised units (0: linear). With a knee c the altitude's
    /// displacement d is stored as asinh(d/c)/asinh(s/c) (s its per-step scale): linear within
    /// ±c, logarithmic beyond, so the network's error in model space costs feet in proportion
    /// to how far the aircraft climbs: level flight (d = 0) gets the finest resolution.
    #[serde(default)]
    pub altitude_knee: f64,
    /// With a knee: the largest |model-space altitude| of the train windows; samples are
    /// clamped to it (sinh grows fast, so an out-of-range sample must not fly to space).
    #[serde(default)]
    pub altitude_knee_max: f64,
}

impl TargetTransform {
    pub fn absolute() -> Self {
        Self { relative: false, scale: vec![], history_scale: vec![], velocity_steps: 0, clock: FutureClock::None, increments: false, altitude_relative: false, altitude_knee: 0.0, altitude_knee_max: 0.0 }
    }

    /// With the altitude's displacements compressed above `knee_m` metres (0: unchanged; only
    /// relative targets have displacements). Call after fitting: the scales must be known.
    pub fn with_altitude_knee(self, knee_m: f64, windows: &[Window], norm: &Normalisation) -> Self {
        if knee_m <= 0.0 || !self.relative {
            return self;
        }
        let mut t = Self { altitude_knee: norm.alt_m.normalise_length(knee_m), altitude_knee_max: f64::INFINITY, ..self };
        let mut max = 0f64;
        for w in windows {
            for v in t.encode_future(&normalised(&w.history, norm), &normalised(&w.future, norm)) {
                max = max.max(v[2].abs());
            }
        }
        t.altitude_knee_max = max.max(1.0);
        t
    }

    /// Scaled displacement → model space (feature f of step j).
    fn compress(&self, j: usize, f: usize, d: f64) -> f64 {
        let s = self.scale[j][f];
        if f == 2 && self.altitude_knee > 0.0 {
            let c = self.altitude_knee;
            (d / c).asinh() / (s / c).asinh()
        } else {
            d / s
        }
    }

    /// Model space → displacement; the inverse of [`Self::compress`].
    fn expand(&self, j: usize, f: usize, y: f64) -> f64 {
        let s = self.scale[j][f];
        if f == 2 && self.altitude_knee > 0.0 {
            let c = self.altitude_knee;
            let y = y.clamp(-self.altitude_knee_max, self.altitude_knee_max);
            c * (y * (s / c).asinh()).sinh()
        } else {
            y * s
        }
    }

    /// The target of `models.target`, fitted on `windows`.
    pub fn of(kind: TargetKind, windows: &[Window], norm: &Normalisation) -> Self {
        match kind {
            TargetKind::Absolute => Self::absolute(),
            TargetKind::Relative => Self::absolute().fitted(windows, norm),
            TargetKind::Residual => Self { velocity_steps: 2, ..Self::absolute() }.fitted(windows, norm),
            TargetKind::Increments => Self { increments: true, ..Self::absolute() }.fitted(windows, norm),
            TargetKind::IncrementsPosition => Self { increments: true, altitude_relative: true, ..Self::absolute() }.fitted(windows, norm),
        }
    }

    /// [`TargetTransform::of`] from a name; an unknown one is an error naming the known ones.
    pub fn from_name(name: &str, windows: &[Window], norm: &Normalisation) -> Result<Self> {
        let kind = crate::util::parse_serde_name::<TargetKind>("models.target", name)?;
        Ok(Self::of(kind, windows, norm))
    }

    /// Where step j's target is measured from (normalised), given the normalised history.
    pub fn origin(&self, hist_n: &[[f64; 3]], j: usize, f: usize) -> f64 {
        let n = hist_n.len();
        let last = hist_n[n - 1][f];
        let k = self.velocity_steps;
        if k == 0 || n <= k {
            return last;
        }
        last + (j + 1) as f64 * (last - hist_n[n - 1 - k][f]) / k as f64
    }

    /// This kind of relative target (`velocity_steps`, `increments`) with its scales fitted on
    /// the train windows.
    fn fitted(self, windows: &[Window], norm: &Normalisation) -> Self {
        let h = windows.first().map_or(0, |w| w.future.len());
        // A high quantile, not the maximum: one glitchy window must not shrink every other
        // window's targets (a maximum made T-CFM's near-term altitude noisy).
        let mut abs: Vec<Vec<Vec<f64>>> = vec![vec![Vec::with_capacity(windows.len()); 3]; h];
        let mut oldest: Vec<Vec<f64>> = vec![Vec::with_capacity(windows.len()); 3];
        for w in windows {
            let hist_n = normalised(&w.history, norm);
            let (first, last) = (hist_n[0], hist_n[hist_n.len() - 1]);
            for f in 0..3 {
                oldest[f].push((first[f] - last[f]).abs());
            }
            for (j, d) in self.displacements(&hist_n, &normalised(&w.future, norm)).into_iter().enumerate() {
                for f in 0..3 {
                    abs[j][f].push(d[f].abs());
                }
            }
        }
        let scale: Vec<[f64; 3]> = abs
            .into_iter()
            .map(|mut per| [0, 1, 2].map(|f| quantile99(&mut per[f]).max(1e-4)))
            .collect();
        let history_scale = oldest.iter_mut().map(|v| quantile99(v).max(1e-4)).collect();
        Self { relative: true, scale, history_scale, clock: FutureClock::None, ..self }
    }

    /// The unscaled targets of one window: each normalised future step minus where it is
    /// measured from.
    fn displacements(&self, hist_n: &[[f64; 3]], fut_n: &[[f64; 3]]) -> Vec<[f64; 3]> {
        (0..fut_n.len())
            .map(|j| {
                [0, 1, 2].map(|f| {
                    let from = if self.steps_from_previous(f) && j > 0 { fut_n[j - 1][f] } else { self.origin(hist_n, j, f) };
                    fut_n[j][f] - from
                })
            })
            .collect()
    }

    /// Whether feature f's step j is measured from step j − 1.
    fn steps_from_previous(&self, f: usize) -> bool {
        self.increments && !(f == 2 && self.altitude_relative)
    }

    /// One window's normalised future → model space (per step, the 3 features).
    pub fn encode_future(&self, hist_n: &[[f64; 3]], fut_n: &[[f64; 3]]) -> Vec<[f64; 3]> {
        if !self.relative {
            return fut_n.to_vec();
        }
        let mut d = self.displacements(hist_n, fut_n);
        for (j, v) in d.iter_mut().enumerate() {
            for f in 0..3 {
                v[f] = self.compress(j, f, v[f]);
            }
        }
        d
    }

    /// Model space → the normalised future; `y(j, f)` is step j's feature f. With
    /// `increments` the positions are the running sum of the decoded steps.
    pub fn decode_future(&self, hist_n: &[[f64; 3]], h: usize, y: impl Fn(usize, usize) -> f64) -> Vec<[f64; 3]> {
        let mut out: Vec<[f64; 3]> = Vec::with_capacity(h);
        for j in 0..h {
            let step = [0, 1, 2].map(|f| {
                if !self.relative {
                    return y(j, f);
                }
                let from = match out.last() {
                    Some(prev) if self.steps_from_previous(f) => prev[f],
                    _ => self.origin(hist_n, j, f),
                };
                from + self.expand(j, f, y(j, f))
            });
            out.push(step);
        }
        out
    }

    /// With `clock` beside the target.
    pub fn with_clock(self, clock: FutureClock) -> Self {
        Self { clock, ..self }
    }

    /// Channels per future step the U-Net generates: the 3 features, and the clock.
    pub fn channels(&self) -> usize {
        3 + usize::from(self.clock == FutureClock::Step)
    }

    /// Appends the clock of step `j` of `h` (nothing without one).
    pub fn push_clock(&self, j: usize, h: usize, out: &mut Vec<f32>) {
        if self.clock == FutureClock::Step {
            out.push(clock_value(j, h));
        }
    }

    /// The pin of the known channels over `h` steps, (H·F) mask and the values of one window
    /// (the same for every window); `None` without a clock.
    pub fn clock_pin(&self, h: usize) -> Option<(Vec<f32>, Vec<f32>)> {
        (self.clock == FutureClock::Step).then(|| {
            let f = self.channels();
            let (mut mask, mut values) = (vec![0f32; h * f], vec![0f32; h * f]);
            for j in 0..h {
                mask[j * f + 3] = 1.0;
                values[j * f + 3] = clock_value(j, h);
            }
            (mask, values)
        })
    }

    /// Features per history step the encoder sees: 3 (positions) or 6 (displacement | position).
    pub fn history_features(&self) -> usize {
        if self.history_scale.is_empty() {
            3
        } else {
            6
        }
    }

    /// Appends one window's encoder input: `hist_n` normalised positions, oldest first.
    pub fn encode_history(&self, hist_n: &[[f64; 3]], out: &mut Vec<f32>) {
        let Some(last) = hist_n.last() else { return };
        for p in hist_n {
            if !self.history_scale.is_empty() {
                out.extend((0..3).map(|f| ((p[f] - last[f]) / self.history_scale[f]) as f32));
            }
            out.extend(p.iter().map(|&v| v as f32));
        }
    }
}

/// Positions → normalised positions.
pub fn normalised(points: &[[f64; 3]], norm: &Normalisation) -> Vec<[f64; 3]> {
    let r = norm.ranges();
    points.iter().map(|p| [r[0].normalise(p[0]), r[1].normalise(p[1]), r[2].normalise(p[2])]).collect()
}

/// The 99th percentile (0 for no values); reorders `v`.
pub fn quantile99(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let k = ((v.len() - 1) as f64 * 0.99).round() as usize;
    *v.select_nth_unstable_by(k, f64::total_cmp).1
}

/// The U-Net configuration a model with this target is built with: the history encoder's input
/// width follows the target's history features.
pub fn unet_for(base: &UnetConfig, target: &TargetTransform) -> UnetConfig {
    UnetConfig { history_dim: target.history_features(), transition_dim: target.channels(), ..base.clone() }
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

    pub fn new(windows: &[Window], norm: &Normalisation) -> Self {
        Self::with_target(windows, norm, &TargetTransform::absolute())
    }

    pub fn with_target(windows: &[Window], norm: &Normalisation, target: &TargetTransform) -> Self {
        let mut history = Vec::new();
        let mut future = Vec::new();
        for w in windows {
            let hist_n = normalised(&w.history, norm);
            target.encode_history(&hist_n, &mut history);
            for (j, y) in target.encode_future(&hist_n, &normalised(&w.future, norm)).into_iter().enumerate() {
                future.extend(y.map(|v| v as f32));
                target.push_clock(j, w.future.len(), &mut future);
            }
        }
        let h = windows.first().map_or(0, |w| w.future.len());
        Self {
            n: windows.len(),
            t: windows.first().map_or(0, |w| w.history.len()),
            h,
            hf: target.history_features(),
            f: target.channels(),
            history,
            future,
            pin_mask: target.clock_pin(h).map(|(mask, _)| mask),
            ..Self::default()
        }
    }

    /// The given windows' conditioning and trajectories, host-side.
    pub fn batch_host(&self, idx: &[usize]) -> HostBatch {
        let (tk, hf, g) = (self.t * self.hf, self.h * self.f, self.g);
        let mut b = HostBatch { tokens: Vec::with_capacity(idx.len() * tk), lengths: None, global: Vec::with_capacity(idx.len() * g), future: Vec::with_capacity(idx.len() * hf), pin: None };
        for &i in idx {
            b.tokens.extend_from_slice(&self.history[i * tk..(i + 1) * tk]);
            b.global.extend_from_slice(&self.global[i * g..(i + 1) * g]);
            b.future.extend_from_slice(&self.future[i * hf..(i + 1) * hf]);
        }
        b.lengths = (!self.lengths.is_empty()).then(|| idx.iter().map(|&i| self.lengths[i]).collect());
        b.pin = self.pin_mask.as_ref().map(|m| if m.len() == hf { m.clone() } else { idx.iter().flat_map(|&i| m[i * hf..(i + 1) * hf].iter().copied()).collect() });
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
    #[serde(default, skip_serializing_if = "crate::util::is_zero")]
    pub patience: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self { steps: 300, batch_size: 32, accumulate: 2, lr: 2e-4, lr_schedule: LrSchedule::Constant, ema_decay: 0.995, ema_start: 50, val_every: 50, val_windows: 256, checkpoint_every: 100, seed: 0, patience: 0 }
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

/// One batch's network input and regression target, host-side: t (B), x_t and the target
/// (B × H × F). Both training paths (burn's autodiff and the fused CPU one) start from the same
/// draw, so they see the same noise and times for the same seed.
pub struct Draw {
    pub t: Vec<f32>,
    pub xt: Vec<f32>,
    pub target: Vec<f32>,
}

/// A training objective: how a batch of clean trajectories becomes the network's input and
/// target (`pin_mask` (H·F) or (B·H·F), see [`WindowSet::pin_mask`]: pinned entries of x_t hold the data).
/// The loss is the MSE over the entries that are not pinned.
pub trait Objective: Sync {
    fn name(&self) -> &'static str;
    /// Every setting that changes what it trains (kept in a checkpoint: one of other settings is
    /// never resumed, whatever the objective's name).
    fn settings(&self) -> String;
    /// The same objective with every window drawn at the time one-step sampling starts from
    /// (pure noise beside the pins): its validation loss is what a one-step sampler depends on.
    fn at_start(&self) -> Box<dyn Objective>;
    fn draw(&self, x1: &[f32], shape: [usize; 3], pin_mask: Option<&[f32]>, rng: &mut ChaCha8Rng) -> Draw;

    /// The loss through burn (autodiff when `net` is an autodiff module).
    fn loss(&self, net: &ConditionalUnet1d, future: Tensor<3>, cond: &Cond, pin_mask: Option<&Tensor<3>>, rng: &mut ChaCha8Rng) -> Tensor<1> {
        let shape = future.dims();
        let device = future.device();
        let x1 = crate::models::unet::host_values(future);
        let mask = pin_mask.map(|m| crate::models::unet::host_values(m.clone()));
        let d = self.draw(&x1, shape, mask.as_deref(), rng);
        let pred = net.forward(Tensor::<1>::from_floats(d.t.as_slice(), &device), tensor3(d.xt, shape, &device), net.encode(cond));
        masked_mse(pred, tensor3(d.target, shape, &device), pin_mask)
    }
}

/// x_t with the pinned entries replaced by the data (`mask` (H·F) repeats over the batch, (B·H·F) is per row).
pub fn pin_host(xt: &mut [f32], x1: &[f32], mask: Option<&[f32]>) {
    if let Some(m) = mask {
        for (i, (v, d)) in xt.iter_mut().zip(x1).enumerate() {
            if m[i % m.len()] > 0.5 {
                *v = *d;
            }
        }
    }
}

/// The masked MSE of `pred` against `target` and its gradient d loss / d pred, host-side
/// (the same normalisation as [`masked_mse`]).
pub fn masked_mse_host(pred: &[f32], target: &[f32], mask: Option<&[f32]>, scale: f32) -> (f64, Vec<f32>) {
    let free = |i: usize| mask.is_none_or(|m| m[i % m.len()] < 0.5);
    let count = (0..pred.len()).filter(|&i| free(i)).count().max(1) as f64;
    let mut loss = 0f64;
    let mut grad = vec![0f32; pred.len()];
    for i in 0..pred.len() {
        if free(i) {
            let d = pred[i] - target[i];
            loss += (d as f64) * (d as f64);
            grad[i] = scale * 2.0 * d / count as f32;
        }
    }
    (loss / count * scale as f64, grad)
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
/// fused CPU path ([`crate::models::unet::FusedUnet`]).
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
    anyhow::ensure!(path == TrainPath::Burn || device.fused(), "the fused training path runs on the CPU (flex) only, not on {}", device.name());
    std::fs::create_dir_all(dir)?;
    let device = device.device()?;
    let run = Run { obj, unet, cfg, train_set, val_set, device: &device, dir, data: train_set.fingerprint(), path };
    let resume = run.resumable()?;
    let start = resume.as_ref().map_or(0, |s| s.step);
    let pb = (show_progress && start < cfg.steps).then(|| crate::util::progress((cfg.steps - start) as u64, obj.name()));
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
        let same = steps_ok && st.unet == *self.unet && st.objective == self.obj.name() && st.objective_settings == self.obj.settings() && st.data == self.data && st.path == self.path && TrainConfig { steps: cfg.steps, ..st.config.clone() } == *cfg;
        Ok((same && st.step <= cfg.steps).then_some(st))
    }

    /// The validation loss, and the same at the one-step start time.
    fn validation(&self, net: &ConditionalUnet1d) -> Option<(f64, f64)> {
        let at = validation_loss(self.obj, net, self.val_set, self.cfg, self.device)?;
        Some((at, validation_loss(self.obj.at_start().as_ref(), net, self.val_set, self.cfg, self.device)?))
    }

    fn save_state(&self, step: usize, curve: &[LossPoint]) -> Result<()> {
        let st = TrainState { step, curve: curve.to_vec(), config: self.cfg.clone(), unet: self.unet.clone(), objective: self.obj.name().into(), objective_settings: self.obj.settings(), data: self.data.clone(), path: self.path };
        crate::util::write_json_atomic(&self.dir.join("state.json"), &st)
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
            let rec = burn::optim::OptimizerRecord::load(dir.join("optim.bpk")).map_err(|e| anyhow::anyhow!("loading optimiser state: {e:?}"))?;
            optim = optim.load_record(rec);
            (start, curve, resumed_from) = (st.step, st.curve, Some(st.step));
        }
        let checkpoint = |net: &ConditionalUnet1d, ema: &ConditionalUnet1d, optim: &ModuleOptimizer, step: usize, curve: &[LossPoint]| -> Result<()> {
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

    fn fused(&self, resume: Option<TrainState>, pb: Option<&indicatif::ProgressBar>) -> Result<Trained> {
        use crate::models::unet::{Adam, Batch, FlatParams, FusedUnet};
        let (obj, cfg, dir, ws) = (self.obj, self.cfg, self.dir, self.train_set);
        let mut template = ConditionalUnet1d::new_seeded(self.unet, self.device, cfg.seed);
        let (mut start, mut curve, mut resumed_from) = (0, Vec::new(), None);
        let mut ema_net = template.clone();
        let mut adam = None;
        if let Some(st) = resume {
            load_module(&mut template, &dir.join("model.bpk"))?;
            load_module(&mut ema_net, &dir.join("ema.bpk"))?;
            let file = dir.join("adam.bin");
            let bytes = std::fs::read(&file).with_context(|| format!("reading {}", file.display()))?;
            adam = Some(Adam::from_bytes(&bytes).with_context(|| format!("{}: not an optimiser state (truncated or of another version)", file.display()))?);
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
            crate::util::write_bytes_atomic(&dir.join("adam.bin"), &adam.to_bytes())?;
            self.save_state(step, curve)
        };
        let (shape_h, shape_f) = (ws.h, ws.f);
        // A run resumed after its early stop trains no further.
        let last = if cfg.plateaued(&curve) { start } else { cfg.steps };
        for step in start..last {
            fused.load(&params);
            let mut grads = vec![0f32; params.len()];
            let mut step_loss = 0.0;
            let micro_n = cfg.accumulate.max(1);
            for micro in 0..micro_n {
                let mut rng = self.rng(step, micro);
                let idx: Vec<usize> = (0..cfg.batch_size).map(|_| rng.random_range(0..ws.n)).collect();
                let hb = ws.batch_host(&idx);
                let d = obj.draw(&hb.future, [idx.len(), shape_h, shape_f], hb.pin.as_deref(), &mut rng);
                let batch = Batch { t: &d.t, x: &d.xt, h: shape_h, tokens: &hb.tokens, n_tokens: ws.t, lengths: hb.lengths.as_deref(), global: &hb.global };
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
    /// Printed before the model's name in its summary line (a dataset or maze; may be empty).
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
        crate::util::write_json_atomic(&j.dir.join("curve.json"), &trained.curve)?;
        Ok((trained, t0.elapsed().as_secs_f64()))
    };
    let say = |j: &TrainJob<'_>, (trained, secs): &(Trained, f64)| {
        if let Some(last) = trained.curve.last() {
            let val = trained.curve.iter().rev().find_map(|p| Some((p.val?, p.val_start)));
            let label = if j.label.is_empty() { String::new() } else { format!("{} ", j.label) };
            let val = val.map(|(v, start)| format!(", validation loss {v:.4}{}", start.map(|v| format!(" ({v:.4} at the one-step start)")).unwrap_or_default()));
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
        .map(|j| std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| one(j))).unwrap_or_else(|_| Err(anyhow::anyhow!("training {} panicked", j.obj.name()))))
        .collect();
    for (j, r) in jobs.iter().zip(results) {
        let r = r?;
        say(j, &r);
        out.push(r.0);
    }
    Ok(out)
}

/// A trained U-Net from its folder (`ema.bpk`) for sampling: burn's network, and the fused CPU
/// copy when the device is flex.
pub fn load_trained(dir: &Path, unet: &UnetConfig, device: DeviceKind) -> Result<(ConditionalUnet1d, Option<super::unet::FastUnet>, Device)> {
    let dev = device.device()?;
    let mut net = ConditionalUnet1d::new_seeded(unet, &dev, 0);
    load_module(&mut net, &model_path(dir))?;
    let fast = device.fused().then(|| super::unet::FastUnet::new(&net));
    Ok((net, fast, dev))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patience_counts_validations_since_the_last_real_improvement() {
        let curve: Vec<LossPoint> = [1.0, 0.9, 0.8995, 0.9, 0.91].iter().enumerate().flat_map(|(i, &v)| [LossPoint { step: 2 * i + 1, train: v, val: None, val_start: None }, LossPoint { step: 2 * i + 2, train: v, val: Some(v), val_start: None }]).collect();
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
