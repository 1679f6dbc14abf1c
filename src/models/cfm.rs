//! Conditional flow matching on the U-Net (the reference's `CFM`), and Euler sampling.
//!
//! Training: x1 = normalised future, x0 ~ N(0, I), t ~ U[0, 1) per window,
//! x_t = t·x1 + (1 − t)·x0 (+ σ·ε), target u = x1 − x0, loss = mean((v_θ(t, x_t, h) − u)²).
//! Sampling: x(0) ~ N(0, I), N Euler steps x_{k+1} = x_k + v_θ(k/N, x_k, h)/N; the history is
//! encoded once per window, not once per step (the reference re-encodes it every step, which
//! gives the same numbers).

use burn::prelude::*;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::unet::{Cond, ConditionalUnet1d, Denoiser};

/// Standard normal draws (host-side, so runs are reproducible on every backend).
pub fn randn(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    use rand::distr::Distribution;
    let normal = rand_distr_normal();
    (0..n).map(|_| normal.sample(rng)).collect()
}

/// Box–Muller standard normal (rand 0.9 without rand_distr).
fn rand_distr_normal() -> impl rand::distr::Distribution<f32> {
    struct N;
    impl rand::distr::Distribution<f32> for N {
        fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> f32 {
            let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
            let u2: f64 = rng.random();
            ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
        }
    }
    N
}

pub fn tensor3(data: Vec<f32>, shape: [usize; 3], device: &Device) -> Tensor<3> {
    Tensor::from_data(TensorData::new(data, shape), device)
}

/// The point on the probability path and its target velocity: x_t = t·x1 + (1 − t)·x0 + σ·ε,
/// u = x1 − x0 (independent CFM with a straight path, torchcfm's `ConditionalFlowMatcher`).
pub fn cfm_path(x0: Tensor<3>, x1: Tensor<3>, t: Tensor<1>, sigma: f64, eps: Option<Tensor<3>>) -> (Tensor<3>, Tensor<3>) {
    let b = t.dims()[0];
    let tb: Tensor<3> = t.reshape([b, 1, 1]);
    let mut xt = tb.clone() * x1.clone() + (tb.neg() + 1.0) * x0.clone();
    if let (true, Some(e)) = (sigma > 0.0, eps) {
        xt = xt + e * sigma;
    }
    (xt, x1 - x0)
}

/// Inpainting: some entries of the generated trajectory are known (planning: the start and goal
/// states). `mask` (1, H, F) is 1 where an entry is pinned, `values` (B, H, F) hold them.
#[derive(Clone, Debug)]
pub struct Pin {
    pub mask: Tensor<3>,
    pub values: Tensor<3>,
}

impl Pin {
    /// x with the pinned entries replaced by their values.
    pub fn apply(&self, x: Tensor<3>) -> Tensor<3> {
        let keep = self.mask.clone().neg() + 1.0;
        x * keep + self.values.clone() * self.mask.clone()
    }

    /// The same pin for K samples per window (rows repeated in place, as [`Cond::repeat_each`]).
    pub fn repeat_each(&self, k: usize) -> Self {
        let [b, h, f] = self.values.dims();
        Self { mask: self.mask.clone(), values: self.values.clone().unsqueeze_dim::<4>(1).repeat_dim(1, k).reshape([b * k, h, f]) }
    }
}

/// Mean squared error over the entries that are not pinned (all of them without a mask): a
/// pinned entry is given, so the network is not asked to produce it.
pub fn masked_mse(pred: Tensor<3>, target: Tensor<3>, pin_mask: Option<&Tensor<3>>) -> Tensor<1> {
    match pin_mask {
        None => (pred - target).powi_scalar(2).mean(),
        Some(m) => {
            let [b, _, _] = pred.dims();
            let free = m.clone().neg() + 1.0;
            let n = (free.clone().sum().into_scalar::<f32>() as f64 * b as f64).max(1.0);
            ((pred - target) * free).powi_scalar(2).sum() / n
        }
    }
}

/// The CFM loss of one batch: `x1` (B, H, F) targets, all normalised. With a pin mask, x_t
/// holds the data at the pinned entries (as sampling will) and the loss skips them.
pub fn cfm_loss(net: &ConditionalUnet1d, x1: Tensor<3>, cond: &Cond, pin_mask: Option<&Tensor<3>>, sigma: f64, rng: &mut ChaCha8Rng) -> Tensor<1> {
    let [b, h, f] = x1.dims();
    let device = x1.device();
    let x0 = tensor3(randn(rng, b * h * f), [b, h, f], &device);
    let t: Vec<f32> = (0..b).map(|_| rng.random::<f32>()).collect();
    let t = Tensor::<1>::from_floats(t.as_slice(), &device);
    let eps = (sigma > 0.0).then(|| tensor3(randn(rng, b * h * f), [b, h, f], &device));
    let (mut xt, target) = cfm_path(x0, x1.clone(), t.clone(), sigma, eps);
    if let Some(m) = pin_mask {
        xt = Pin { mask: m.clone(), values: x1 }.apply(xt);
    }
    let v = net.forward(t, xt, net.encode(cond));
    masked_mse(v, target, pin_mask)
}

/// T-CFM's training objective.
pub struct Cfm {
    pub sigma: f64,
}

impl super::train::Objective for Cfm {
    fn name(&self) -> &'static str {
        "tcfm"
    }
    fn loss(&self, net: &ConditionalUnet1d, future: Tensor<3>, cond: &Cond, pin_mask: Option<&Tensor<3>>, rng: &mut ChaCha8Rng) -> Tensor<1> {
        cfm_loss(net, future, cond, pin_mask, self.sigma, rng)
    }
}

/// K samples for each of `b` windows → (B·K, H, F), sample r of window r / K (samples of one
/// window are adjacent). `steps` Euler steps from t = 0 to 1; a pin is applied to the initial
/// noise and after every step (inpainting).
#[allow(clippy::too_many_arguments)]
pub fn cfm_sample(
    net: &dyn Denoiser,
    cond: &Cond,
    b: usize,
    horizon: usize,
    k: usize,
    steps: usize,
    rng: &mut ChaCha8Rng,
    pin: Option<&Pin>,
    device: &Device,
) -> Tensor<3> {
    let f = net.transition_dim();
    let enc = net.encode(&cond.repeat_each(k));
    let pin = pin.map(|p| p.repeat_each(k));
    let mut x = tensor3(randn(rng, b * k * horizon * f), [b * k, horizon, f], device);
    if let Some(p) = &pin {
        x = p.apply(x);
    }
    let n = steps.max(1);
    for i in 0..n {
        let t = Tensor::<1>::full([b * k], i as f32 / n as f32, device);
        let v = net.forward(t, x.clone(), enc.clone());
        x = x + v / n as f32;
        if let Some(p) = &pin {
            x = p.apply(x);
        }
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cfm_path_at_t0_is_noise_at_t1_is_data_and_the_target_is_the_difference() {
        let device = Device::flex();
        let mut rng = <ChaCha8Rng as rand::SeedableRng>::seed_from_u64(3);
        let x0 = tensor3(randn(&mut rng, 2 * 4 * 3), [2, 4, 3], &device);
        let x1 = tensor3(randn(&mut rng, 2 * 4 * 3), [2, 4, 3], &device);
        let diff = |a: Tensor<3>, b: Tensor<3>| (a - b).abs().max().into_scalar::<f32>();
        let (xt, u) = cfm_path(x0.clone(), x1.clone(), Tensor::from_floats([0.0, 1.0], &device), 0.0, None);
        let xt0 = xt.clone().slice([0..1, 0..4, 0..3]);
        let xt1 = xt.slice([1..2, 0..4, 0..3]);
        assert!(diff(xt0, x0.clone().slice([0..1, 0..4, 0..3])) < 1e-7, "t = 0 gives the noise");
        assert!(diff(xt1, x1.clone().slice([1..2, 0..4, 0..3])) < 1e-7, "t = 1 gives the data");
        assert!(diff(u, x1.clone() - x0.clone()) < 1e-7, "target x1 − x0 whatever t");
        let (xm, _) = cfm_path(x0.clone(), x1.clone(), Tensor::from_floats([0.25, 0.25], &device), 0.0, None);
        assert!(diff(xm, x1 * 0.25 + x0 * 0.75) < 1e-6);
    }

    #[test]
    fn normal_draws_have_unit_moments() {
        let mut rng = <ChaCha8Rng as rand::SeedableRng>::seed_from_u64(1);
        let v = randn(&mut rng, 200_000);
        let m = v.iter().map(|x| *x as f64).sum::<f64>() / v.len() as f64;
        let var = v.iter().map(|x| (*x as f64 - m).powi(2)).sum::<f64>() / v.len() as f64;
        assert!(m.abs() < 0.01 && (var - 1.0).abs() < 0.02, "{m} {var}");
    }
}
