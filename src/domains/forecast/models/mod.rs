//! The aircraft forecasters. Each maps a history window (raw lon °, lat °, alt m on the 30-s
//! grid) to K sampled futures in the same units. Deterministic baselines return one sample.

pub mod baselines;
pub mod flightbert;
pub mod spread;
pub mod target;
pub mod tcfm;

/// One position on the grid: [lon deg, lat deg, alt m].
pub type Pos = [f64; 3];

pub trait Forecaster {
    fn name(&self) -> String;
    /// `k` futures of `future` steps each, one step = `step_s` seconds after the previous
    /// (the first one step after the last history point).
    /// A sampler's failure (a device error) is an error, never an empty forecast.
    fn forecast(&self, history: &[Pos], future: usize, step_s: f64, k: usize, seed: u64) -> anyhow::Result<Vec<Vec<Pos>>>;
    /// True when the forecast ignores `seed` and `k` (evaluated once, reported for every seed).
    fn deterministic(&self) -> bool {
        false
    }
    /// Many windows at once (models that batch override this).
    fn forecast_batch(
        &self,
        histories: &[Vec<Pos>],
        future: usize,
        step_s: f64,
        k: usize,
        seed: u64,
    ) -> anyhow::Result<Vec<Vec<Vec<Pos>>>> {
        histories.iter().map(|h| self.forecast(h, future, step_s, k, seed)).collect()
    }
    /// Sampling steps of a generative model; 0 for deterministic baselines.
    fn sampling_steps(&self) -> i64 {
        0
    }
}
