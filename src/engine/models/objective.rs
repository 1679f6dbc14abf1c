//! Training objectives: how a batch of clean trajectories becomes the network's input and
//! regression target (T-CFM's and DDPM's implement [`Objective`]), and the masked loss both
//! training paths take.

use burn::prelude::*;
use rand_chacha::ChaCha8Rng;

use super::noise::tensor3;
use super::unet::{Cond, ConditionalUnet1d};

/// One batch's network input and regression target, host-side: t (B), x_t and the target
/// (B × H × F). Both training paths (burn's autodiff and the fused CPU one) start from the same
/// draw, so they see the same noise and times for the same seed.
pub struct Draw {
    pub t: Vec<f32>,
    pub xt: Vec<f32>,
    pub target: Vec<f32>,
}

/// A training objective: how a batch of clean trajectories becomes the network's input and
/// target (`pin_mask` (H·F) or (B·H·F), see [`super::train::WindowSet::pin_mask`]: pinned entries of x_t hold the data).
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
    fn loss(
        &self,
        net: &ConditionalUnet1d,
        future: Tensor<3>,
        cond: &Cond,
        pin_mask: Option<&Tensor<3>>,
        rng: &mut ChaCha8Rng,
    ) -> Tensor<1> {
        let shape = future.dims();
        let device = future.device();
        let x1 = crate::engine::models::unet::host_values(future);
        let mask = pin_mask.map(|m| crate::engine::models::unet::host_values(m.clone()));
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

/// Mean squared error over the entries that are not pinned (all of them without a mask): a
/// pinned entry is given, so the network is not asked to produce it.
pub fn masked_mse(pred: Tensor<3>, target: Tensor<3>, pin_mask: Option<&Tensor<3>>) -> Tensor<1> {
    match pin_mask {
        None => (pred - target).powi_scalar(2).mean(),
        Some(m) => {
            let (b, rows) = (pred.dims()[0], m.dims()[0].max(1));
            let free = m.clone().neg() + 1.0;
            // A shared mask (1, H, F) counts once per row; a per-row one already counts them all.
            let n = (free.clone().sum().into_scalar::<f32>() as f64 * (b / rows) as f64).max(1.0);
            ((pred - target) * free).powi_scalar(2).sum() / n
        }
    }
}
