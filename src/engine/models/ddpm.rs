//! The DDPM baseline on the same U-Net (the reference's `GaussianDiffusion`): cosine schedule
//! (s = 0.008), T = 100, the network predicts x0, x̂0 clipped to [−1, 1] at every step.
//! With N = T steps it samples the reference's ancestral chain; with N < T it takes N strided
//! deterministic DDIM steps (η = 0) over the same schedule, so that accuracy against steps can
//! be compared with T-CFM fairly (the reference has no fewer-steps sampler).

use burn::prelude::*;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::cfm::Pin;
use super::noise::{randn, tensor3};
use super::unet::Denoiser;

#[derive(Debug, Clone)]
pub struct Schedule {
    pub t: usize,
    /// ᾱ_t for t = 0..T−1.
    pub alphas_cumprod: Vec<f64>,
    pub betas: Vec<f64>,
}

impl Schedule {
    pub fn cosine(t: usize) -> Self {
        let s = 0.008;
        let f = |k: f64| (((k / t as f64) + s) / (1.0 + s) * std::f64::consts::FRAC_PI_2).cos().powi(2);
        let ab: Vec<f64> = (0..=t).map(|k| f(k as f64) / f(0.0)).collect();
        let betas: Vec<f64> = (0..t).map(|k| (1.0 - ab[k + 1] / ab[k]).clamp(0.0, 0.999)).collect();
        let mut alphas_cumprod = Vec::with_capacity(t);
        let mut acc = 1.0;
        for b in &betas {
            acc *= 1.0 - b;
            alphas_cumprod.push(acc);
        }
        Self { t, alphas_cumprod, betas }
    }
}

pub struct Ddpm {
    pub schedule: Schedule,
    /// Share of the windows drawn at t = T − 1 instead (see [`super::cfm::one_step_times`]).
    pub one_step_share: f64,
}

impl super::objective::Objective for Ddpm {
    fn name(&self) -> &'static str {
        "ddpm"
    }
    fn settings(&self) -> String {
        let ab = &self.schedule.alphas_cumprod;
        format!("T {} alphas_cumprod {:?}..{:?} one_step_share {}", self.schedule.t, ab.first(), ab.last(), self.one_step_share)
    }
    fn at_start(&self) -> Box<dyn super::objective::Objective> {
        Box::new(Ddpm { schedule: self.schedule.clone(), one_step_share: 1.0 })
    }
    fn draw(&self, x0: &[f32], [b, h, f]: [usize; 3], pin_mask: Option<&[f32]>, rng: &mut ChaCha8Rng) -> super::objective::Draw {
        let mut ts: Vec<usize> = (0..b).map(|_| rng.random_range(0..self.schedule.t)).collect();
        let noise = randn(rng, b * h * f);
        super::cfm::one_step_times(&mut ts, self.one_step_share, self.schedule.t - 1, rng);
        let sa: Vec<f32> = ts.iter().map(|&t| self.schedule.alphas_cumprod[t].sqrt() as f32).collect();
        let sb: Vec<f32> = ts.iter().map(|&t| (1.0 - self.schedule.alphas_cumprod[t]).sqrt() as f32).collect();
        let per = h * f;
        let mut xt: Vec<f32> = (0..b * per).map(|i| sa[i / per] * x0[i] + sb[i / per] * noise[i]).collect();
        // Diffuser's apply_conditioning: the noisy plan holds the known states.
        super::objective::pin_host(&mut xt, x0, pin_mask);
        // The reference feeds the integer step to the sinusoidal embedding; the target is x0.
        super::objective::Draw { t: ts.iter().map(|&t| t as f32).collect(), xt, target: x0.to_vec() }
    }
}

/// K samples for each of `b` windows (B·K, H, F) in `steps` steps (see the module doc), each row
/// conditioned on its row of `enc` (B·K rows, as [`super::cfm::cfm_sample`]); a pin
/// holds its entries at every step, as Diffuser's apply_conditioning.
#[allow(clippy::too_many_arguments)]
pub fn ddpm_sample(
    net: &dyn Denoiser,
    sched: &Schedule,
    enc: Option<Tensor<2>>,
    b: usize,
    horizon: usize,
    k: usize,
    steps: usize,
    rng: &mut ChaCha8Rng,
    pin: Option<&Pin>,
    device: &Device,
) -> Tensor<3> {
    let f = net.transition_dim();
    let n_rows = b * k;
    let pin = pin.map(|p| p.repeat_each(k));
    let mut x = tensor3(randn(rng, n_rows * horizon * f), [n_rows, horizon, f], device);
    if let Some(p) = &pin {
        x = p.apply(x);
    }
    let ab = &sched.alphas_cumprod;
    let n = steps.clamp(1, sched.t);
    // Strided steps from T−1 down to 0 (exactly every step when n = T).
    let taus: Vec<usize> = (0..n).map(|i| ((n - 1 - i) * (sched.t - 1)) / (n - 1).max(1)).collect();
    let taus: Vec<usize> = if n == 1 { vec![sched.t - 1] } else { taus };
    for (i, &tau) in taus.iter().enumerate() {
        let t = Tensor::<1>::full([n_rows], tau as f32, device);
        let x0 = net.forward(t, x.clone(), enc.clone()).clamp(-1.0, 1.0);
        let last = i + 1 == taus.len();
        if n == sched.t {
            // Ancestral DDPM posterior step (the reference's sampler).
            let ab_prev = if tau == 0 { 1.0 } else { ab[tau - 1] };
            let beta = sched.betas[tau];
            let c1 = beta * ab_prev.sqrt() / (1.0 - ab[tau]);
            let c2 = (1.0 - ab_prev) * (1.0 - beta).sqrt() / (1.0 - ab[tau]);
            let mean = x0 * c1 + x * c2;
            x = if tau > 0 {
                let var = (beta * (1.0 - ab_prev) / (1.0 - ab[tau])).max(1e-20);
                mean + tensor3(randn(rng, n_rows * horizon * f), [n_rows, horizon, f], device) * var.sqrt()
            } else {
                mean
            };
        } else if last {
            x = x0;
        } else {
            let next = taus[i + 1];
            let eps = (x - x0.clone() * ab[tau].sqrt()) / (1.0 - ab[tau]).sqrt();
            x = x0 * ab[next].sqrt() + eps * (1.0 - ab[next]).sqrt();
        }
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
    fn cosine_schedule_matches_the_reference_values() {
        let s = Schedule::cosine(100);
        assert!((s.betas[0] - 6.3128e-4).abs() < 1e-7, "{}", s.betas[0]);
        assert!((s.betas[1] - 1.1169e-3).abs() < 1e-7);
        assert!((s.betas[49] - 3.0593e-2).abs() < 1e-6);
        assert!((s.betas[98] - 0.74994).abs() < 1e-5);
        assert_eq!(s.betas[99], 0.999);
        assert!((s.alphas_cumprod[0] - 0.999369).abs() < 1e-6);
        assert!((s.alphas_cumprod[49] - 0.493844).abs() < 1e-6);
        assert!((s.alphas_cumprod[99] - 2.43e-7).abs() < 1e-8);
    }
}
