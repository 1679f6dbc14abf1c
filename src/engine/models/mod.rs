//! The generative models on the shared U-Net: samplers, objectives, trainer, devices.

pub mod card;
pub mod cfm;
pub mod ddpm;
pub mod noise;
pub mod objective;
pub mod train;
pub mod unet;

/// Model sizes and training budgets: `quick` (minutes on 2 cores), `standard` (quick's
/// networks trained until validation stops improving, within about an hour per run on 2 cores)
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
        crate::engine::util::parse_serde_name("profile", name)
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
    pub fn sampler(self, ddpm_timesteps: usize, prediction: cfm::CfmPrediction) -> Sampler {
        match self {
            Generative::Tcfm => Sampler::Cfm(prediction),
            Generative::Ddpm => Sampler::Ddpm(ddpm::Schedule::cosine(ddpm_timesteps)),
        }
    }

    /// Its training objective; `one_step_share`: the share of windows drawn where a one-step
    /// sample starts (0: the reference's uniform times).
    pub fn objective(
        self,
        sigma: f64,
        ddpm_timesteps: usize,
        prediction: cfm::CfmPrediction,
        one_step_share: f64,
    ) -> Box<dyn objective::Objective> {
        match self {
            Generative::Tcfm => Box::new(cfm::Cfm { sigma, prediction, one_step_share }),
            Generative::Ddpm => Box::new(ddpm::Ddpm { schedule: ddpm::Schedule::cosine(ddpm_timesteps), one_step_share }),
        }
    }
}

/// The compute device by its config name ([`DeviceKind`]'s serde names); unknown names are errors.
pub fn device(name: &str) -> anyhow::Result<burn::prelude::Device> {
    crate::engine::util::parse_serde_name::<DeviceKind>("device", name)?.device()
}

/// Whether sampling on this device runs the fused CPU path ([`unet::FastUnet`]).
pub fn fused_sampling(device_name: &str) -> bool {
    crate::engine::util::from_serde_name::<DeviceKind>(device_name) == Some(DeviceKind::Flex)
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

/// Which generative sampler a U-Net model runs (T-CFM's Euler steps or DDPM's chain).
pub enum Sampler {
    Cfm(cfm::CfmPrediction),
    Ddpm(ddpm::Schedule),
}

impl Sampler {
    /// K samples for each of `b` windows (B·K, H, F), see [`cfm::cfm_sample`] / [`ddpm::ddpm_sample`]
    /// (`enc`: B·K rows); a pin (B rows) holds its entries at every step.
    #[allow(clippy::too_many_arguments)]
    pub fn sample(
        &self,
        net: &dyn unet::Denoiser,
        enc: Option<burn::prelude::Tensor<2>>,
        b: usize,
        horizon: usize,
        k: usize,
        steps: usize,
        rng: &mut rand_chacha::ChaCha8Rng,
        pin: Option<&cfm::Pin>,
        device: &burn::prelude::Device,
    ) -> burn::prelude::Tensor<3> {
        match self {
            Sampler::Cfm(p) => cfm::cfm_sample(net, *p, enc, b, horizon, k, steps, rng, pin, device),
            Sampler::Ddpm(s) => ddpm::ddpm_sample(net, s, enc, b, horizon, k, steps, rng, pin, device),
        }
    }

    /// Which generative model this sampler belongs to (its name is the metric and folder name).
    pub fn generative(&self) -> Generative {
        match self {
            Sampler::Cfm(_) => Generative::Tcfm,
            Sampler::Ddpm(_) => Generative::Ddpm,
        }
    }
}

/// A trained U-Net with its sampler, ready to sample on its device: what every domain's
/// generative model evaluates with (on the CPU, the fused path over the same weights).
pub struct TrainedUnet {
    pub sampler: Sampler,
    pub net: unet::ConditionalUnet1d,
    /// The fused CPU path over the same weights, when the device is the CPU (flex).
    pub fast: Option<unet::FastUnet>,
    pub device: burn::prelude::Device,
    /// Windows per sampling call.
    pub batch: usize,
    /// Encode each window's history once for its K samples (the same vectors up to float
    /// rounding: burn-flex's matrix products sum in another order for another row count, so
    /// the samples move in the last bits). Off for evaluations, whose committed rows stay bit
    /// for bit; on for live serving, where it takes a quarter off a one-step cycle.
    pub share_encoding: bool,
}

impl TrainedUnet {
    /// On the CPU ("flex"), sampling runs the fused path ([`unet::FastUnet`], the same function,
    /// several times faster than burn there).
    pub fn new(
        sampler: Sampler,
        net: unet::ConditionalUnet1d,
        device_kind: DeviceKind,
        device: burn::prelude::Device,
        batch: usize,
    ) -> Self {
        let fast = device_kind.fused().then(|| unet::FastUnet::new(&net));
        Self { sampler, net, fast, device, batch: batch.max(1), share_encoding: false }
    }

    /// The model a train stage left in `dir` (its EMA weights).
    pub fn load(
        dir: &std::path::Path,
        unet: &unet::UnetConfig,
        device_kind: DeviceKind,
        sampler: Sampler,
        batch: usize,
    ) -> anyhow::Result<Self> {
        let device = device_kind.device()?;
        let mut net = unet::ConditionalUnet1d::new_seeded(unet, &device, 0);
        train::load_module(&mut net, &train::model_path(dir))?;
        Ok(Self::new(sampler, net, device_kind, device, batch))
    }

    pub fn denoiser(&self) -> &dyn unet::Denoiser {
        match &self.fast {
            Some(f) => f,
            None => &self.net,
        }
    }

    /// The conditioning vectors of K samples per window (B·K rows, a window's K adjacent).
    pub fn encoding(&self, cond: &unet::Cond, k: usize) -> Option<burn::prelude::Tensor<2>> {
        let net = self.denoiser();
        if self.share_encoding {
            net.encode(cond).map(|e| unet::repeat_rows(e, k))
        } else {
            net.encode(&cond.repeat_each(k))
        }
    }

    /// K samples for each of the `b` windows of chunk `chunk` (B·K·H·F values, row-major): the
    /// chunk's noise is stream `chunk` of `seed`, so a window's samples do not depend on how
    /// many windows came before it in other chunks.
    #[allow(clippy::too_many_arguments)]
    pub fn sample(
        &self,
        cond: &unet::Cond,
        b: usize,
        horizon: usize,
        k: usize,
        steps: usize,
        seed: u64,
        chunk: usize,
        pin: Option<&cfm::Pin>,
    ) -> anyhow::Result<Vec<f32>> {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(chunk as u64);
        let x = self.sampler.sample(self.denoiser(), self.encoding(cond, k), b, horizon, k, steps, &mut rng, pin, &self.device);
        x.into_data().convert::<f32>().try_to_vec::<f32>().map_err(|e| anyhow::anyhow!("reading samples back from the device: {e:?}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_shared_encoding_gives_the_same_samples_up_to_rounding() {
        use rand::SeedableRng;
        let device = DeviceKind::Flex.device().unwrap();
        let cfg = unet::UnetConfig { dim: 8, ..unet::UnetConfig::default() };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let hist = noise::tensor3(noise::randn(&mut rng, 6 * 10 * 3), [6, 10, 3], &device);
        let cond = unet::Cond::tokens(hist);
        for sampler in [Sampler::Cfm(cfm::CfmPrediction::Data), Sampler::Ddpm(ddpm::Schedule::cosine(20))] {
            let mut m =
                TrainedUnet::new(sampler, unet::ConditionalUnet1d::new_seeded(&cfg, &device, 5), DeviceKind::Flex, device.clone(), 6);
            let each = m.sample(&cond, 6, 16, 4, 3, 9, 0, None).unwrap();
            m.share_encoding = true;
            let shared = m.sample(&cond, 6, 16, 4, 3, 9, 0, None).unwrap();
            assert_eq!(each.len(), 6 * 4 * 16 * 3);
            let worst = each.iter().zip(&shared).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
            assert!(worst < 1e-4, "{}: samples differ by {worst}", m.sampler.generative().name());
            // The K samples of a window still differ (each its own noise).
            assert!((0..16 * 3).any(|i| shared[i] != shared[16 * 3 + i]));
        }
    }
}
