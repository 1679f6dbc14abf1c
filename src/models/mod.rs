//! Forecasters. Each maps a history window (raw lon °, lat °, alt m on the 30-s grid) to K
//! sampled futures in the same units. Deterministic baselines return one sample.

pub mod baselines;
pub mod cfm;
pub mod ddpm;
pub mod flightbert;
pub mod tcfm;
pub mod train;
pub mod unet;

/// One position on the grid: [lon deg, lat deg, alt m].
pub type Pos = [f64; 3];

pub trait Forecaster {
    fn name(&self) -> String;
    /// `k` futures of `future` steps each, one step = `step_s` seconds after the previous
    /// (the first one step after the last history point).
    fn forecast(&self, history: &[Pos], future: usize, step_s: f64, k: usize, seed: u64) -> Vec<Vec<Pos>>;
    /// True when the forecast ignores `seed` and `k` (evaluated once, reported for every seed).
    fn deterministic(&self) -> bool {
        false
    }
    /// Many windows at once (models that batch override this).
    fn forecast_batch(&self, histories: &[Vec<Pos>], future: usize, step_s: f64, k: usize, seed: u64) -> Vec<Vec<Vec<Pos>>> {
        histories.iter().map(|h| self.forecast(h, future, step_s, k, seed)).collect()
    }
    /// Sampling steps of a generative model; 0 for deterministic baselines.
    fn sampling_steps(&self) -> i64 {
        0
    }
}

/// The compute device by name: "flex" (pure-Rust CPU, the default), "ndarray" (deprecated,
/// slower; `--features ndarray`), "cuda" / "wgpu" (GPU builds with those features).
pub fn device(name: &str) -> anyhow::Result<burn::prelude::Device> {
    use burn::prelude::Device;
    match name {
        "flex" | "cpu" => Ok(Device::flex()),
        #[cfg(feature = "ndarray")]
        "ndarray" => Ok(Device::ndarray()),
        #[cfg(feature = "cuda")]
        "cuda" => Ok(Device::cuda(0)),
        #[cfg(feature = "wgpu")]
        "wgpu" => Ok(Device::wgpu(Default::default())),
        other => anyhow::bail!("unknown or not compiled-in device {other:?} (this build has: flex{}{}{})",
            if cfg!(feature = "ndarray") { ", ndarray" } else { "" },
            if cfg!(feature = "cuda") { ", cuda" } else { "" },
            if cfg!(feature = "wgpu") { ", wgpu" } else { "" }),
    }
}

/// Whether sampling on this device runs the fused CPU path ([`unet::FastUnet`]).
pub fn fused_sampling(device_name: &str) -> bool {
    matches!(device_name, "flex" | "cpu")
}

/// Builds a module with weights drawn from `seed`. burn seeds a process-wide generator, so
/// every seeded initialisation shares this one lock: two cannot interleave their draws.
pub fn seeded_init<T>(device: &burn::prelude::Device, seed: u64, init: impl FnOnce() -> T) -> T {
    static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _guard = INIT.lock().unwrap_or_else(|e| e.into_inner());
    device.seed(seed);
    init()
}
