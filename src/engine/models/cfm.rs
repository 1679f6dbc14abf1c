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

use super::noise::{randn, tensor3};
use super::unet::Denoiser;

/// Inpainting: some entries of the generated trajectory are known (a plan's start and goal
/// states; a position reported at the start). `mask` (1, H, F)
/// (every row) or (B, H, F) (one per row) is 1 where an entry is pinned, `values` (B, H, F) hold them.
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
        let each = |t: &Tensor<3>| t.clone().unsqueeze_dim::<4>(1).repeat_dim(1, k).reshape([b * k, h, f]);
        let mask = if self.mask.dims()[0] == b && b > 1 { each(&self.mask) } else { self.mask.clone() };
        Self { mask, values: each(&self.values) }
    }
}

/// What the network outputs for T-CFM (serde names as in the config files).
///
/// `velocity` is the reference: v(t, x_t) regressed on x1 − x0. The network must then carry
/// −x0, white noise at every position, through its output; the reference U-Net has no skip at
/// full resolution (its top skip is computed and never used), so with a short training the
/// noise leaks into the samples (measured: 1-step samples worst at the first
/// and last steps, ADE far above DDPM's). `data` regresses x1 itself and samples with the
/// same straight-path Euler steps through v = (x̂1 − x_t)/(1 − t): the same flow at the optimum,
/// and every sample is a network output, so no noise is left in it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CfmPrediction {
    #[default]
    Velocity,
    Data,
}

impl CfmPrediction {
    /// In words, for reports.
    pub fn describe(self) -> &'static str {
        match self {
            CfmPrediction::Velocity => "the velocity x1 − x0",
            CfmPrediction::Data => "the data",
        }
    }
}

/// T-CFM's training objective: x1 = data, x0 ~ N(0, I), t ~ U[0, 1) per window,
/// x_t = t·x1 + (1 − t)·x0 (+ σ·ε), target x1 − x0 (or x1, see [`CfmPrediction`]). With a pin
/// mask, x_t holds the data at the pinned entries (as sampling will) and the loss skips them.
#[derive(Debug, Clone, Default)]
pub struct Cfm {
    pub sigma: f64,
    pub prediction: CfmPrediction,
    /// Share of the windows drawn at t = 0 instead (see [`one_step_times`]); 0: the reference.
    pub one_step_share: f64,
}

impl super::objective::Objective for Cfm {
    fn name(&self) -> &'static str {
        "tcfm"
    }
    fn settings(&self) -> String {
        format!("sigma {} prediction {:?} one_step_share {}", self.sigma, self.prediction, self.one_step_share)
    }
    fn at_start(&self) -> Box<dyn super::objective::Objective> {
        Box::new(Cfm { one_step_share: 1.0, ..self.clone() })
    }
    fn draw(&self, x1: &[f32], [b, h, f]: [usize; 3], pin_mask: Option<&[f32]>, rng: &mut ChaCha8Rng) -> super::objective::Draw {
        let x0 = randn(rng, b * h * f);
        let mut t: Vec<f32> = (0..b).map(|_| rng.random::<f32>()).collect();
        one_step_times(&mut t, self.one_step_share, 0.0, rng);
        let eps = (self.sigma > 0.0).then(|| randn(rng, b * h * f));
        let per = h * f;
        let mut xt: Vec<f32> = (0..b * per).map(|i| t[i / per] * x1[i] + (1.0 - t[i / per]) * x0[i]).collect();
        if let Some(e) = eps {
            xt.iter_mut().zip(e).for_each(|(v, e)| *v += e * self.sigma as f32);
        }
        super::objective::pin_host(&mut xt, x1, pin_mask);
        let target = match self.prediction {
            CfmPrediction::Velocity => x1.iter().zip(&x0).map(|(a, z)| a - z).collect(),
            CfmPrediction::Data => x1.to_vec(),
        };
        super::objective::Draw { t, xt, target }
    }
}

/// Moves a `share` of the drawn times to `start`, the time a one-step sample starts from (T-CFM's
/// t = 0, DDPM's T − 1): there the input is pure noise and the network's output is the whole
/// plan, a regression on the pins alone that uniform times visit rarely. Draws nothing when
/// `share` is 0, so the reference's random stream is kept.
pub fn one_step_times<T: Copy>(t: &mut [T], share: f64, start: T, rng: &mut ChaCha8Rng) {
    if share > 0.0 {
        for v in t.iter_mut() {
            if rng.random::<f64>() < share {
                *v = start;
            }
        }
    }
}

/// K samples for each of `b` windows → (B·K, H, F), sample r of window r / K (samples of one
/// window are adjacent), each row conditioned on its row of `enc` (the encoding of its window,
/// B·K rows). `steps` Euler steps from t = 0 to 1; a pin is applied to the initial noise and
/// after every step (inpainting). `prediction`: what the network outputs.
#[allow(clippy::too_many_arguments)]
pub fn cfm_sample(
    net: &dyn Denoiser,
    prediction: CfmPrediction,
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
    let pin = pin.map(|p| p.repeat_each(k));
    let mut x = tensor3(randn(rng, b * k * horizon * f), [b * k, horizon, f], device);
    if let Some(p) = &pin {
        x = p.apply(x);
    }
    let n = steps.max(1);
    for i in 0..n {
        let t = Tensor::<1>::full([b * k], i as f32 / n as f32, device);
        let y = net.forward(t, x.clone(), enc.clone());
        x = match prediction {
            CfmPrediction::Velocity => x + y / n as f32,
            // v = (x̂1 − x)/(1 − t) with 1 − t = (n − i)/n: the last step lands on x̂1.
            CfmPrediction::Data => x.clone() + (y - x) / (n - i) as f32,
        };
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
    fn cfm_draw_lies_on_the_straight_path_and_its_target_is_data_minus_noise() {
        use crate::engine::models::objective::Objective;
        let mut rng = <ChaCha8Rng as rand::SeedableRng>::seed_from_u64(3);
        let x1 = randn(&mut rng, 64 * 4 * 3);
        let d = Cfm { prediction: CfmPrediction::Velocity, ..Cfm::default() }.draw(&x1, [64, 4, 3], None, &mut rng);
        assert!(d.t.iter().all(|t| (0.0..1.0).contains(t)) && d.t.iter().any(|&t| t < 0.2) && d.t.iter().any(|&t| t > 0.8));
        for (i, (&xt, &u)) in d.xt.iter().zip(&d.target).enumerate() {
            let (t, x0) = (d.t[i / 12], x1[i] - u);
            assert!((xt - (t * x1[i] + (1.0 - t) * x0)).abs() < 1e-5, "x_t = t·x1 + (1 − t)·x0");
        }
        // A pin holds the data in x_t.
        let mask: Vec<f32> = (0..12).map(|i| (i < 3) as u8 as f32).collect();
        let d = Cfm { prediction: CfmPrediction::Data, ..Cfm::default() }.draw(&x1, [64, 4, 3], Some(&mask), &mut rng);
        assert!((0..64).all(|s| (0..3).all(|j| d.xt[s * 12 + j] == x1[s * 12 + j])) && d.xt[3] != x1[3]);
        assert_eq!(d.target, x1, "data prediction regresses x1 itself");
    }

    #[test]
    fn a_one_step_share_moves_that_share_of_windows_to_pure_noise_and_none_draws_as_the_reference() {
        use crate::engine::models::objective::Objective;
        let mut rng = <ChaCha8Rng as rand::SeedableRng>::seed_from_u64(4);
        let x1 = randn(&mut rng, 2000 * 4 * 3);
        let (mut a, mut b) = (rng.clone(), rng.clone());
        let plain = Cfm { prediction: CfmPrediction::Data, ..Cfm::default() }.draw(&x1, [2000, 4, 3], None, &mut a);
        let shared = Cfm { prediction: CfmPrediction::Data, one_step_share: 0.3, ..Cfm::default() }.draw(&x1, [2000, 4, 3], None, &mut b);
        let zeros = shared.t.iter().filter(|&&t| t == 0.0).count();
        assert!((500..700).contains(&zeros), "{zeros} of 2000 windows at t = 0 for a share of 0.3");
        for (i, (&p, &s)) in plain.t.iter().zip(&shared.t).enumerate() {
            assert!(s == 0.0 || s == p, "window {i}: a time either kept or moved to 0");
            if s == 0.0 && p != 0.0 {
                // At t = 0 the input is the noise alone: the same noise the plain draw mixed in.
                let x0 = |j: usize| (plain.xt[j] - p * x1[j]) / (1.0 - p);
                assert!((0..12).all(|j| (shared.xt[i * 12 + j] - x0(i * 12 + j)).abs() < 1e-3));
            }
        }
        // A share of 0 draws nothing more: the reference's stream, draw for draw.
        let mut c = rng.clone();
        let zero = Cfm { prediction: CfmPrediction::Data, ..Cfm::default() }.draw(&x1, [2000, 4, 3], None, &mut c);
        assert_eq!((zero.t, zero.xt), (plain.t, plain.xt));
        let mut d = rng.clone();
        let dd = crate::engine::models::ddpm::Ddpm { schedule: crate::engine::models::ddpm::Schedule::cosine(64), one_step_share: 0.5 }
            .draw(&x1, [2000, 4, 3], None, &mut d);
        let last = dd.t.iter().filter(|&&t| t == 63.0).count();
        assert!((900..1100).contains(&last), "DDPM: {last} of 2000 windows at T − 1 for a share of 0.5");
    }

    #[test]
    fn at_start_draws_every_window_where_one_step_sampling_starts_and_settings_tell_objectives_apart() {
        use crate::engine::models::ddpm::{Ddpm, Schedule};
        use crate::engine::models::objective::Objective;
        let mut rng = <ChaCha8Rng as rand::SeedableRng>::seed_from_u64(5);
        let x1 = randn(&mut rng, 300 * 4 * 3);
        let cfm = Cfm { prediction: CfmPrediction::Data, one_step_share: 0.5, ..Cfm::default() };
        assert!(cfm.at_start().draw(&x1, [300, 4, 3], None, &mut rng.clone()).t.iter().all(|&t| t == 0.0));
        let ddpm = Ddpm { schedule: Schedule::cosine(64), one_step_share: 0.0 };
        assert!(ddpm.at_start().draw(&x1, [300, 4, 3], None, &mut rng.clone()).t.iter().all(|&t| t == 63.0));
        // A checkpoint keeps these: any setting that changes training must change them.
        let variants = [
            cfm.settings(),
            Cfm { one_step_share: 0.0, ..cfm.clone() }.settings(),
            Cfm { prediction: CfmPrediction::Velocity, ..cfm.clone() }.settings(),
            Cfm { sigma: 0.1, ..cfm.clone() }.settings(),
            ddpm.settings(),
            Ddpm { schedule: Schedule::cosine(256), one_step_share: 0.0 }.settings(),
            Ddpm { schedule: Schedule::cosine(64), one_step_share: 0.5 }.settings(),
        ];
        let distinct: std::collections::BTreeSet<&String> = variants.iter().collect();
        assert_eq!(distinct.len(), variants.len(), "{variants:?}");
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
