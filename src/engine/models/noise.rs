//! Seeded standard-normal draws and host vectors as tensors: every random draw of the models
//! comes from a ChaCha8 stream a config seed names.

use burn::prelude::*;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Standard normal draws (host-side, so runs are reproducible on every backend).
pub fn randn(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    use rand::distr::Distribution;
    let normal = rand_distr_normal();
    (0..n).map(|_| normal.sample(rng)).collect()
}

pub fn tensor3(data: Vec<f32>, shape: [usize; 3], device: &Device) -> Tensor<3> {
    Tensor::from_data(TensorData::new(data, shape), device)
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
