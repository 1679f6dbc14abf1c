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

/// One learnt model trained several times (training seeds `train.seed + r`, see
/// `models.replicas`): evaluation seed `s` samples replica `s mod n`, so a report's spread over
/// its seeds holds the trainings' spread as well as the draws' (the paper: three models per
/// method). One replica forecasts exactly as the model alone.
pub struct Replicas<F>(pub Vec<F>);

impl<F: Forecaster> Replicas<F> {
    fn of(&self, seed: u64) -> &F {
        &self.0[(seed % self.0.len().max(1) as u64) as usize]
    }
}

impl<F: Forecaster> Forecaster for Replicas<F> {
    fn name(&self) -> String {
        self.0[0].name()
    }
    fn forecast(&self, history: &[Pos], future: usize, step_s: f64, k: usize, seed: u64) -> anyhow::Result<Vec<Vec<Pos>>> {
        self.of(seed).forecast(history, future, step_s, k, seed)
    }
    /// A deterministic model trained more than once differs between seeds: each seed its own training.
    fn deterministic(&self) -> bool {
        self.0.len() == 1 && self.0[0].deterministic()
    }
    fn forecast_batch(
        &self,
        histories: &[Vec<Pos>],
        future: usize,
        step_s: f64,
        k: usize,
        seed: u64,
    ) -> anyhow::Result<Vec<Vec<Vec<Pos>>>> {
        self.of(seed).forecast_batch(histories, future, step_s, k, seed)
    }
    fn sampling_steps(&self) -> i64 {
        self.0[0].sampling_steps()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A deterministic forecaster that flies `id` degrees east of the last history point.
    struct Fixed(f64);
    impl Forecaster for Fixed {
        fn name(&self) -> String {
            "fixed".into()
        }
        fn deterministic(&self) -> bool {
            true
        }
        fn forecast(&self, h: &[Pos], future: usize, _: f64, _: usize, _: u64) -> anyhow::Result<Vec<Vec<Pos>>> {
            let l = h[h.len() - 1];
            Ok(vec![vec![[l[0] + self.0, l[1], l[2]]; future]])
        }
    }

    #[test]
    fn evaluation_seed_s_samples_replica_s_mod_n() {
        let h = vec![vec![[1.0, 2.0, 3.0]]];
        let east = |m: &Replicas<Fixed>, seed| m.forecast_batch(&h, 2, 30.0, 1, seed).unwrap()[0][0][1][0];
        let three = Replicas(vec![Fixed(0.0), Fixed(1.0), Fixed(2.0)]);
        assert_eq!([0, 1, 2, 3, 4].map(|s| east(&three, s)), [1.0, 2.0, 3.0, 1.0, 2.0]);
        // Trained more than once, a deterministic model is scored at every seed; once, as itself.
        assert!(!three.deterministic() && Replicas(vec![Fixed(0.0)]).deterministic());
        assert_eq!(three.name(), "fixed");
    }
}
