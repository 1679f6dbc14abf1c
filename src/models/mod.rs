//! Forecasters. Each maps a history window (raw lon °, lat °, alt m on the 30-s grid) to K
//! sampled futures in the same units. Deterministic baselines return one sample.

pub mod baselines;
pub mod cfm;
pub mod ddpm;
pub mod flightbert;
pub mod tcfm;
pub mod train;
pub mod unet;

/// Model sizes and training budgets: `quick` (minutes on 2 cores), `standard` (quick's
/// networks trained until validation stops improving, within about an hour per forecast run)
/// or `paper` (the reference's).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Profile {
    #[default]
    Quick,
    Standard,
    Paper,
}

impl Profile {
    /// From a command-line name; an unknown one is an error, never a default.
    pub fn from_name(name: &str) -> anyhow::Result<Self> {
        crate::util::parse_serde_name("profile", name)
    }

    /// `--profile NAME` over a loaded `[models]` section: the profile's models replace it. When
    /// the section was edited away from its own profile, say so: an edit that a command-line
    /// profile throws away silently is a result the user did not ask for. Returns whether an
    /// edit was replaced.
    pub fn apply<M: PartialEq>(name: &str, models: &mut M, own: Profile, of: impl Fn(Profile) -> M) -> anyhow::Result<bool> {
        let p = Self::from_name(name)?;
        let edited = *models != of(own);
        if edited {
            eprintln!("note: --profile {name} replaces the config's [models], which differs from its own profile's; leave --profile out to train what the config says");
        }
        *models = of(p);
        Ok(edited)
    }
}

/// The compute device (serde names as in the config files). GPU kinds exist in every build so
/// that a config naming one reads the same everywhere; [`DeviceKind::device`] says when this
/// build lacks it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DeviceKind {
    /// burn-flex, the pure-Rust CPU backend ("cpu" reads as this too).
    #[default]
    #[serde(alias = "cpu")]
    Flex,
    Ndarray,
    Cuda,
    Wgpu,
}

impl DeviceKind {
    pub fn name(self) -> &'static str {
        match self {
            DeviceKind::Flex => "flex",
            DeviceKind::Ndarray => "ndarray",
            DeviceKind::Cuda => "cuda",
            DeviceKind::Wgpu => "wgpu",
        }
    }
    pub fn device(self) -> anyhow::Result<burn::prelude::Device> {
        use burn::prelude::Device;
        match self {
            DeviceKind::Flex => Ok(Device::flex()),
            #[cfg(feature = "ndarray")]
            DeviceKind::Ndarray => Ok(Device::ndarray()),
            #[cfg(feature = "wgpu")]
            DeviceKind::Wgpu => Ok(Device::wgpu(Default::default())),
            // No `cuda` feature: burn's cuda backend downloads an LLVM bundle in its build
            // script, which fails offline (Cargo.toml). wgpu reaches NVIDIA GPUs through Vulkan.
            DeviceKind::Cuda => anyhow::bail!("device \"cuda\" is not available: burn's cuda backend cannot be built offline (its build script downloads LLVM); build with `--features wgpu` and use device \"wgpu\" (Vulkan) for NVIDIA GPUs"),
            #[allow(unreachable_patterns)]
            other => anyhow::bail!("device {:?} is not compiled into this build (this build has: flex{}{}); rebuild with `--features {}`", other.name(),
                if cfg!(feature = "ndarray") { ", ndarray" } else { "" },
                if cfg!(feature = "wgpu") { ", wgpu" } else { "" },
                other.name()),
        }
    }
    /// Whether sampling runs the fused CPU path.
    pub fn fused(self) -> bool {
        fused_sampling(self.name())
    }
}

/// The two generative models on the shared U-Net; their names are the folder and metric names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Generative {
    Tcfm,
    Ddpm,
}

impl Generative {
    pub const ALL: [Generative; 2] = [Generative::Tcfm, Generative::Ddpm];

    pub fn name(self) -> &'static str {
        self.pick("tcfm", "ddpm")
    }

    /// The T-CFM or the DDPM value of a per-model setting.
    pub fn pick<T>(self, tcfm: T, ddpm: T) -> T {
        match self {
            Generative::Tcfm => tcfm,
            Generative::Ddpm => ddpm,
        }
    }

    /// Its sampler; `ddpm_timesteps` is DDPM's T, `prediction` what T-CFM's network outputs.
    pub fn sampler(self, ddpm_timesteps: usize, prediction: cfm::CfmPrediction) -> tcfm::Sampler {
        match self {
            Generative::Tcfm => tcfm::Sampler::Cfm(prediction),
            Generative::Ddpm => tcfm::Sampler::Ddpm(ddpm::Schedule::cosine(ddpm_timesteps)),
        }
    }

    /// Its training objective; `one_step_share`: the share of windows drawn where a one-step
    /// sample starts (0: the reference's uniform times).
    pub fn objective(self, sigma: f64, ddpm_timesteps: usize, prediction: cfm::CfmPrediction, one_step_share: f64) -> Box<dyn train::Objective> {
        match self {
            Generative::Tcfm => Box::new(cfm::Cfm { sigma, prediction, one_step_share }),
            Generative::Ddpm => Box::new(ddpm::Ddpm { schedule: ddpm::Schedule::cosine(ddpm_timesteps), one_step_share }),
        }
    }
}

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

/// The compute device by its config name ([`DeviceKind`]'s serde names); unknown names are errors.
pub fn device(name: &str) -> anyhow::Result<burn::prelude::Device> {
    crate::util::parse_serde_name::<DeviceKind>("device", name)?.device()
}

/// Whether sampling on this device runs the fused CPU path ([`unet::FastUnet`]).
pub fn fused_sampling(device_name: &str) -> bool {
    crate::util::from_serde_name::<DeviceKind>(device_name) == Some(DeviceKind::Flex)
}

/// Builds a module with weights drawn from `seed`. burn seeds a process-wide generator, so
/// every seeded initialisation shares this one lock: two cannot interleave their draws. burn
/// draws a parameter lazily, at its first use, so every parameter is drawn here, inside the
/// lock, in visit order (the order a first `clone` or visit would draw them in): otherwise two
/// models built on two threads would draw from each other's seed.
pub fn seeded_init<T: burn::module::Module>(device: &burn::prelude::Device, seed: u64, init: impl FnOnce() -> T) -> T {
    struct Draw;
    impl burn::module::ModuleVisitor for Draw {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<burn::prelude::Tensor<D>>) {
            let _ = param.val();
        }
    }
    static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _guard = INIT.lock().unwrap_or_else(|e| e.into_inner());
    device.seed(seed);
    let m = init();
    m.visit(&mut Draw);
    m
}
