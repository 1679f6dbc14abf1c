//! The authors' ConditionalUnet1D (diffusion_policy's temporal U-Net with FiLM), on burn.
//!
//! dim 32, dim_mults (1, 4, 8), kernel 3, GroupNorm(8), Mish; conditional residual blocks whose
//! FiLM is bias-only from [history encoding (LSTM h_n, 32) | time embedding (32)]; a one-layer
//! LSTM encodes the 10-step history. 2,389,603 parameters at this size (unit-tested).
//!
//! Quirks of the reference, decided on purpose:
//! - the top skip (the 60-long, 32-channel map) is computed by the reference and never used; we
//!   do not keep it either: using it would change the architecture and the parameter count.
//! - both up stages upsample (so the horizon must be divisible by 4), as in the reference.
//! - the sinusoidal embedding is fed the raw time: t ∈ [0, 1) for CFM (most frequencies then
//!   barely move, a known weakness of the reference) and the integer step for DDPM. We keep
//!   it for faithfulness; `time_scale` multiplies t before the sinusoid if one wants the
//!   diffusion-style scaling (default 1, the reference).

use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig, ConvTranspose1d, ConvTranspose1dConfig};
use burn::nn::{GroupNorm, GroupNormConfig, Initializer, Linear, LinearConfig, Lstm, LstmConfig, PaddingConfig1d};
use burn::prelude::*;
use serde::{Deserialize, Serialize};

mod fast;
mod fused;
pub use fast::FastUnet;
pub use fused::{Adam, Batch, FlatParams, FusedUnet};

/// Random network inputs for the fused paths' tests, drawn in one order (x, tokens, global).
#[cfg(test)]
struct TestInputs {
    x: Vec<f32>,
    tokens: Vec<f32>,
    n_tokens: usize,
    lengths: Option<Vec<usize>>,
    global: Vec<f32>,
    t: Vec<f32>,
}

#[cfg(test)]
impl TestInputs {
    /// Tokens: 10 per row, or up to the longest of `lengths`; t cycles through values inside
    /// and outside [0, 1).
    fn random(cfg: &UnetConfig, b: usize, h: usize, lengths: Option<Vec<usize>>, rng: &mut rand_chacha::ChaCha8Rng) -> Self {
        use crate::engine::models::noise::randn;
        let x = randn(rng, b * h * cfg.transition_dim);
        let n_tokens = if cfg.history_dim > 0 { lengths.as_ref().map_or(10, |l| *l.iter().max().unwrap()) } else { 0 };
        let tokens = randn(rng, b * n_tokens * cfg.history_dim);
        let global = randn(rng, b * cfg.global_dim);
        let t = (0..b).map(|i| [0.0, 0.3, 0.5, 0.9, 42.0][i % 5]).collect();
        Self { x, tokens, n_tokens, lengths, global, t }
    }

    fn cond(&self, cfg: &UnetConfig, device: &Device) -> Cond {
        let b = self.t.len();
        Cond {
            tokens: (self.n_tokens > 0)
                .then(|| crate::engine::models::noise::tensor3(self.tokens.clone(), [b, self.n_tokens, cfg.history_dim], device)),
            lengths: self.lengths.clone(),
            global: (cfg.global_dim > 0).then(|| Tensor::from_data(TensorData::new(self.global.clone(), [b, cfg.global_dim]), device)),
        }
    }
}

/// The largest |a − b| and the largest |a| (the scale a difference is judged against).
#[cfg(test)]
fn worst_and_scale(a: &[f32], b: &[f32]) -> (f32, f32) {
    (a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max), a.iter().map(|v| v.abs()).fold(0f32, f32::max))
}

/// The shapes every domain gives the network (for the fused paths' tests): name, config, batch,
/// horizon, token counts per row (None: all equal).
#[cfg(test)]
fn domain_shapes() -> Vec<(&'static str, UnetConfig, usize, usize, Option<Vec<usize>>)> {
    vec![
        // Aircraft: F = 3, H = 60, an LSTM over the 10-step history.
        ("aircraft", UnetConfig { dim: 16, ..UnetConfig::default() }, 3, 60, None),
        // Prisoner: F = 2, H = 120, an LSTM over 1..32 detections of different counts + a global vector.
        ("prisoner", UnetConfig { dim: 16, transition_dim: 2, global_dim: 3, ..UnetConfig::default() }, 4, 120, Some(vec![1, 32, 7, 19])),
        // Planning: F = 11 (action, observation and the pinned context), H = 384, unconditional (time embedding only).
        ("planning", UnetConfig { dim: 8, transition_dim: 11, history_dim: 0, ..UnetConfig::default() }, 2, 384, None),
    ]
}

/// A tensor's values on the host (panics if the device cannot read it back: a broken invariant).
pub fn host_values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    fast::values(t)
}

/// What a window is conditioned on, batched: a sequence of tokens for the LSTM (aircraft
/// history, prisoner detections; right-padded when `lengths` differ), a global vector, both or
/// neither (planning: the U-Net then sees only the time embedding).
#[derive(Clone, Debug, Default)]
pub struct Cond {
    /// (B, T, token features).
    pub tokens: Option<Tensor<3>>,
    /// Valid tokens per row (1..=T); `None`: every row is T long.
    pub lengths: Option<Vec<usize>>,
    /// (B, global features).
    pub global: Option<Tensor<2>>,
}

impl Cond {
    pub fn tokens(tokens: Tensor<3>) -> Self {
        Self { tokens: Some(tokens), lengths: None, global: None }
    }

    /// Every row repeated `k` times in place (row r → rows r·k .. r·k + k − 1), for K samples.
    pub fn repeat_each(&self, k: usize) -> Self {
        let tokens = self.tokens.as_ref().map(|t| {
            let [b, l, f] = t.dims();
            t.clone().unsqueeze_dim::<4>(1).repeat_dim(1, k).reshape([b * k, l, f])
        });
        let global = self.global.as_ref().map(|g| repeat_rows(g.clone(), k));
        let lengths = self.lengths.as_ref().map(|ls| ls.iter().flat_map(|&l| std::iter::repeat_n(l, k)).collect());
        Self { tokens, lengths, global }
    }
}

/// Every row of `t` (B, E) repeated `k` times in place (row r → rows r·k .. r·k + k − 1).
pub fn repeat_rows(t: Tensor<2>, k: usize) -> Tensor<2> {
    let [b, f] = t.dims();
    t.unsqueeze_dim::<3>(1).repeat_dim(1, k).reshape([b * k, f])
}

/// The network as the samplers see it: burn's forward ([`ConditionalUnet1d`], any device) or
/// the fused CPU path ([`FastUnet`]), which compute the same function.
pub trait Denoiser {
    /// The conditioning vector [LSTM(tokens) | global] (B, E), `None` for an unconditional net.
    fn encode(&self, cond: &Cond) -> Option<Tensor<2>>;
    /// Velocity (CFM) or x0 (DDPM) for x (B, H, F) at time t (B).
    fn forward(&self, t: Tensor<1>, x: Tensor<3>, encoding: Option<Tensor<2>>) -> Tensor<3>;
    /// F: features per future step (the history may have more, see `TargetTransform`).
    fn transition_dim(&self) -> usize;
}

impl Denoiser for ConditionalUnet1d {
    fn encode(&self, cond: &Cond) -> Option<Tensor<2>> {
        ConditionalUnet1d::encode(self, cond)
    }
    fn forward(&self, t: Tensor<1>, x: Tensor<3>, encoding: Option<Tensor<2>>) -> Tensor<3> {
        ConditionalUnet1d::forward(self, t, x, encoding)
    }
    fn transition_dim(&self) -> usize {
        self.final_conv.weight.dims()[0]
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct UnetConfig {
    pub dim: usize,
    pub dim_mults: Vec<usize>,
    pub kernel_size: usize,
    pub n_groups: usize,
    /// Features per step of the generated trajectory (aircraft: lon, lat, alt; prisoner: x, y;
    /// planning: action | observation).
    pub transition_dim: usize,
    /// Features per token of the sequence the LSTM encodes; 0: no LSTM. Aircraft: 3 (positions),
    /// or 6 with the relative target (displacement from the last point | position), set by the
    /// train stage; prisoner: 3 (Δt, x, y of a detection).
    pub history_dim: usize,
    pub lstm_dim: usize,
    /// Width of a global conditioning vector appended to the LSTM encoding (prisoner: known
    /// hideout and start time, 3); 0: none.
    pub global_dim: usize,
    pub time_scale: f64,
}

impl Default for UnetConfig {
    fn default() -> Self {
        Self {
            dim: 32,
            dim_mults: vec![1, 4, 8],
            kernel_size: 3,
            n_groups: 8,
            transition_dim: 3,
            history_dim: 3,
            lstm_dim: 32,
            global_dim: 0,
            time_scale: 1.0,
        }
    }
}

impl UnetConfig {
    /// Width of the conditioning vector the FiLM layers see besides the time embedding.
    pub fn cond_dim(&self) -> usize {
        if self.history_dim > 0 { self.lstm_dim } else { 0 }.saturating_add(self.global_dim)
    }
}

/// Mish, x·tanh(softplus(x)), with one exponential: with e = exp(x) and n = e(e + 2),
/// tanh(log(1 + e)) = n / (n + 2). burn's `mish` calls exp, log1p and tanh (scalar libm on
/// burn-flex), which was a third of a training step; this is the same function to f32
/// rounding (unit-tested against burn's, values and gradients). x is capped at 20 inside the
/// exponential: there n/(n + 2) is 1 in f32 and its gradient 0, as for the exact function.
pub fn mish<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let e = x.clone().clamp_max(20.0).exp();
    let n = e.clone() * (e + 2.0);
    x * (n.clone() / (n + 2.0))
}

/// The reference's sinusoidal-embedding frequencies: dim/2 of them, 1 down to 1/10000.
fn sinusoid_freqs(dim: usize) -> Vec<f32> {
    let half = dim / 2;
    let scale = (10000f64).ln() / (half as f64 - 1.0);
    (0..half).map(|k| (-(k as f64) * scale).exp() as f32).collect()
}

/// Channels-last layers. The network runs on (batch, length, channels) activations so that a
/// convolution is one matrix product of (batch·length, k·c_in) rows with (k·c_in, c_out)
/// weights: burn-flex's NCL convolution multiplies each window's small (c_out × c_in)·(c_in × L)
/// blocks one by one on one core, while one tall product fills both cores. The parameters stay
/// burn's `Conv1d`/`GroupNorm`/`ConvTranspose1d` with their usual shapes (records and the
/// parameter count unchanged); only the forward differs, and unit tests check it against
/// burn's own NCL forward.
mod cl {
    use burn::nn::conv::{Conv1d, ConvTranspose1d};
    use burn::nn::GroupNorm;
    use burn::prelude::*;

    /// Zero rows before and after along the length axis.
    fn pad_len(x: Tensor<3>, before: usize, after: usize) -> Tensor<3> {
        let [b, _, c] = x.dims();
        let device = x.device();
        let mut parts = Vec::with_capacity(3);
        if before > 0 {
            parts.push(Tensor::zeros([b, before, c], &device));
        }
        parts.push(x);
        if after > 0 {
            parts.push(Tensor::zeros([b, after, c], &device));
        }
        Tensor::cat(parts, 1)
    }

    /// (rows, k_in) · (k_in, c_out) + bias → (b, l, c_out).
    fn project(rows: Tensor<3>, w: Tensor<2>, bias: Option<Tensor<1>>) -> Tensor<3> {
        let [b, l, k_in] = rows.dims();
        let c_out = w.dims()[1];
        let mut y = rows.reshape([b * l, k_in]).matmul(w);
        if let Some(bias) = bias {
            y = y + bias.unsqueeze_dim(0);
        }
        y.reshape([b, l, c_out])
    }

    /// Conv1d weight (c_out, c_in, k) → (k·c_in, c_out), rows ordered kernel tap first.
    fn taps(conv: &Conv1d) -> Tensor<2> {
        let [c_out, c_in, k] = conv.weight.dims();
        conv.weight.val().permute([2, 1, 0]).reshape([k * c_in, c_out])
    }

    /// Conv1d with stride 1 and "same" padding k/2 (k odd), or stride 2, kernel 3, padding 1.
    pub fn conv(conv: &Conv1d, x: Tensor<3>) -> Tensor<3> {
        let [b, l, c] = x.dims();
        let k = conv.kernel_size;
        let bias = conv.bias.as_ref().map(|p| p.val());
        if k == 1 {
            let [c_out, c_in, _] = conv.weight.dims();
            return project(x, conv.weight.val().reshape([c_out, c_in]).transpose(), bias);
        }
        let xp = pad_len(x, k / 2, k / 2);
        let rows = if conv.stride == 1 {
            Tensor::cat((0..k).map(|j| xp.clone().slice([0..b, j..j + l, 0..c])).collect(), 2)
        } else {
            assert!(conv.stride == 2 && k == 3 && l % 2 == 0, "channels-last conv: stride 2 needs kernel 3 and an even length");
            // Row o needs xp[2o], xp[2o + 1], xp[2o + 2]: pairs by reshaping, then the third tap.
            let pairs = xp.clone().slice([0..b, 0..l, 0..c]).reshape([b, l / 2, 2 * c]);
            let third = xp.slice([0..b, 2..l + 2, 0..c]).reshape([b, l / 2, 2 * c]).slice([0..b, 0..l / 2, 0..c]);
            Tensor::cat(vec![pairs, third], 2)
        };
        project(rows, taps(conv), bias)
    }

    /// ConvTranspose1d with kernel 4, stride 2, padding 1 (length doubles): output 2m is
    /// W₁ᵀx[m] + W₃ᵀx[m−1] and output 2m+1 is W₂ᵀx[m] + W₀ᵀx[m+1], so one product of the rows
    /// [x[m−1] | x[m] | x[m+1]] with a (3·c_in, 2·c_out) weight gives both, interleaved.
    pub fn conv_transpose(conv: &ConvTranspose1d, x: Tensor<3>) -> Tensor<3> {
        assert!(
            conv.kernel_size == 4 && conv.stride == 2 && conv.padding == 1 && conv.groups == 1,
            "channels-last transposed conv: kernel 4, stride 2, padding 1 only"
        );
        let [b, l, c] = x.dims();
        let [c_in, c_out, _] = conv.weight.dims();
        let device = x.device();
        let xp = pad_len(x, 1, 1);
        let rows = Tensor::cat((0..3).map(|j| xp.clone().slice([0..b, j..j + l, 0..c])).collect(), 2);
        let w = |k: usize| conv.weight.val().slice([0..c_in, 0..c_out, k..k + 1]).reshape([c_in, c_out]);
        let zero = || Tensor::<2>::zeros([c_in, c_out], &device);
        let even = Tensor::cat(vec![w(3), w(1), zero()], 0);
        let odd = Tensor::cat(vec![zero(), w(2), w(0)], 0);
        let y = project(rows, Tensor::cat(vec![even, odd], 1), None).reshape([b, 2 * l, c_out]);
        match &conv.bias {
            Some(bias) => y + bias.val().unsqueeze_dims(&[0, 1]),
            None => y,
        }
    }

    /// GroupNorm over (length, channels of the group), affine per channel.
    pub fn group_norm(norm: &GroupNorm, x: Tensor<3>) -> Tensor<3> {
        let [b, l, c] = x.dims();
        let g = norm.num_groups;
        let n = (l * (c / g)) as f64;
        let x = x.reshape([b, l, g, c / g]);
        let mean = x.clone().sum_dim(3).sum_dim(1) / n;
        let xc = x - mean;
        let var = xc.clone().square().sum_dim(3).sum_dim(1) / n;
        let y = (xc / (var + norm.epsilon).sqrt()).reshape([b, l, c]);
        match (&norm.gamma, &norm.beta) {
            (Some(gamma), Some(beta)) => y * gamma.val().unsqueeze_dims(&[0, 1]) + beta.val().unsqueeze_dims(&[0, 1]),
            _ => y,
        }
    }
}

/// Conv1d → GroupNorm → Mish.
#[derive(Module, Debug)]
pub struct Conv1dBlock {
    conv: Conv1d,
    norm: GroupNorm,
}

impl Conv1dBlock {
    fn new(c_in: usize, c_out: usize, k: usize, groups: usize, device: &Device) -> Self {
        Self {
            conv: Conv1dConfig::new(c_in, c_out, k).with_padding(PaddingConfig1d::Explicit(k / 2, k / 2)).init(device),
            norm: GroupNormConfig::new(groups, c_out).init(device),
        }
    }
    /// x and the result are channels-last (B, L, C).
    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        mish(cl::group_norm(&self.norm, cl::conv(&self.conv, x)))
    }
}

/// Conditional residual block: block1 → + Linear(Mish(cond)) → block2 → + residual.
#[derive(Module, Debug)]
pub struct ResBlock {
    block1: Conv1dBlock,
    block2: Conv1dBlock,
    cond: Linear,
    residual: Option<Conv1d>,
}

impl ResBlock {
    fn new(c_in: usize, c_out: usize, cond_dim: usize, cfg: &UnetConfig, device: &Device) -> Self {
        Self {
            block1: Conv1dBlock::new(c_in, c_out, cfg.kernel_size, cfg.n_groups, device),
            block2: Conv1dBlock::new(c_out, c_out, cfg.kernel_size, cfg.n_groups, device),
            cond: LinearConfig::new(cond_dim, c_out).init(device),
            residual: (c_in != c_out).then(|| Conv1dConfig::new(c_in, c_out, 1).init(device)),
        }
    }
    /// x channels-last (B, L, C); `cond_act` is Mish(cond), shared by every block.
    fn forward(&self, x: Tensor<3>, cond_act: Tensor<2>) -> Tensor<3> {
        let h = self.block1.forward(x.clone());
        let e: Tensor<3> = self.cond.forward(cond_act).unsqueeze_dim(1);
        let h = self.block2.forward(h + e);
        let r = match &self.residual {
            Some(c) => cl::conv(c, x),
            None => x,
        };
        h + r
    }
}

#[derive(Module, Debug)]
pub struct Down {
    res1: ResBlock,
    res2: ResBlock,
    down: Option<Conv1d>,
}

#[derive(Module, Debug)]
pub struct Up {
    res1: ResBlock,
    res2: ResBlock,
    up: ConvTranspose1d,
}

#[derive(Module, Debug)]
pub struct ConditionalUnet1d {
    time1: Linear,
    time2: Linear,
    lstm: Option<Lstm>,
    downs: Vec<Down>,
    mid1: ResBlock,
    mid2: ResBlock,
    ups: Vec<Up>,
    final_block: Conv1dBlock,
    final_conv: Conv1d,
    dim: usize,
    global_dim: usize,
    time_scale: f64,
}

impl ConditionalUnet1d {
    pub fn new(cfg: &UnetConfig, device: &Device) -> Self {
        let dims: Vec<usize> = std::iter::once(cfg.transition_dim).chain(cfg.dim_mults.iter().map(|m| m * cfg.dim)).collect();
        let in_out: Vec<(usize, usize)> = dims.windows(2).map(|w| (w[0], w[1])).collect();
        let cond_dim = cfg.dim + cfg.cond_dim();
        let n = in_out.len();
        let downs = in_out
            .iter()
            .enumerate()
            .map(|(i, &(a, b))| Down {
                res1: ResBlock::new(a, b, cond_dim, cfg, device),
                res2: ResBlock::new(b, b, cond_dim, cfg, device),
                down: (i + 1 < n)
                    .then(|| Conv1dConfig::new(b, b, 3).with_stride(2).with_padding(PaddingConfig1d::Explicit(1, 1)).init(device)),
            })
            .collect();
        let mid = *dims.last().expect("at least one level");
        // Up stages mirror in_out[1..] in reverse; every one of them upsamples (reference quirk).
        let ups = in_out[1..]
            .iter()
            .rev()
            .map(|&(a, b)| Up {
                res1: ResBlock::new(b * 2, a, cond_dim, cfg, device),
                res2: ResBlock::new(a, a, cond_dim, cfg, device),
                up: ConvTranspose1dConfig::new([a, a], 4).with_stride(2).with_padding(1).init(device),
            })
            .collect();
        let bound = 1.0 / (cfg.lstm_dim as f64).sqrt();
        Self {
            time1: LinearConfig::new(cfg.dim, cfg.dim * 4).init(device),
            time2: LinearConfig::new(cfg.dim * 4, cfg.dim).init(device),
            // PyTorch's LSTM init: every weight and bias ~ U(−1/√hidden, 1/√hidden).
            lstm: (cfg.history_dim > 0).then(|| {
                LstmConfig::new(cfg.history_dim, cfg.lstm_dim, true)
                    .with_initializer(Initializer::Uniform { min: -bound, max: bound })
                    .init(device)
            }),
            downs,
            mid1: ResBlock::new(mid, mid, cond_dim, cfg, device),
            mid2: ResBlock::new(mid, mid, cond_dim, cfg, device),
            ups,
            final_block: Conv1dBlock::new(cfg.dim, cfg.dim, cfg.kernel_size, cfg.n_groups, device),
            final_conv: Conv1dConfig::new(cfg.dim, cfg.transition_dim, 1).init(device),
            dim: cfg.dim,
            global_dim: cfg.global_dim,
            time_scale: cfg.time_scale,
        }
    }

    /// Initialises the weights from `seed` (see [`super::seeded_init`]).
    pub fn new_seeded(cfg: &UnetConfig, device: &Device, seed: u64) -> Self {
        super::seeded_init(device, seed, || Self::new(cfg, device))
    }

    /// LSTM over the (B, T, F) tokens, oldest first → the hidden state after each row's last
    /// valid token (B, lstm_dim): a packed sequence's result for right-padded rows.
    pub fn encode_tokens(&self, tokens: Tensor<3>, lengths: Option<&[usize]>) -> Option<Tensor<2>> {
        let lstm = self.lstm.as_ref()?;
        let [b, t, _] = tokens.dims();
        let (out, state) = lstm.forward(tokens, None);
        match lengths {
            Some(ls) if ls.iter().any(|&l| l != t) => {
                // One-hot over time at the last valid token; gradients flow only through it.
                let mut sel = vec![0f32; b * t];
                for (r, &l) in ls.iter().enumerate() {
                    sel[r * t + l.clamp(1, t) - 1] = 1.0;
                }
                let sel: Tensor<3> = Tensor::from_data(TensorData::new(sel, [b, t, 1]), &out.device());
                let h = out.dims()[2];
                Some((out * sel).sum_dim(1).reshape([b, h]))
            }
            _ => Some(state.hidden),
        }
    }

    /// The conditioning vector [LSTM(tokens) | global] (B, E); `None` when the net has neither.
    pub fn encode(&self, cond: &Cond) -> Option<Tensor<2>> {
        let tokens = match (&self.lstm, &cond.tokens) {
            (Some(_), Some(t)) => self.encode_tokens(t.clone(), cond.lengths.as_deref()),
            _ => None,
        };
        let global = if self.global_dim > 0 { cond.global.clone() } else { None };
        match (tokens, global) {
            (Some(a), Some(g)) => Some(Tensor::cat(vec![a, g], 1)),
            (a, g) => a.or(g),
        }
    }

    /// Sinusoidal embedding [sin | cos] of t (B) with the reference's frequencies.
    fn time_embedding(&self, t: Tensor<1>) -> Tensor<2> {
        let freqs = sinusoid_freqs(self.dim);
        let device = t.device();
        let f: Tensor<2> = Tensor::<1>::from_floats(freqs.as_slice(), &device).unsqueeze_dim(0);
        let arg = (t * self.time_scale).unsqueeze_dim(1) * f;
        Tensor::cat(vec![arg.clone().sin(), arg.cos()], 1)
    }

    /// Velocity (CFM) or x0 (DDPM) for x (B, H, F) at time t (B), given the conditioning
    /// vector of [`Self::encode`].
    pub fn forward(&self, t: Tensor<1>, x: Tensor<3>, encoding: Option<Tensor<2>>) -> Tensor<3> {
        let te = self.time_embedding(t);
        let te = self.time2.forward(mish(self.time1.forward(te)));
        let cond = match encoding {
            Some(e) => Tensor::cat(vec![e, te], 1),
            None => te,
        };
        // Every block's FiLM applies Mish to the same cond first: do it once.
        let cond = mish(cond);
        // Channels-last throughout: x is already (B, H, F).
        let mut h = x;
        let mut skips = Vec::new();
        for (i, d) in self.downs.iter().enumerate() {
            h = d.res1.forward(h, cond.clone());
            h = d.res2.forward(h, cond.clone());
            if i > 0 {
                // The top skip is never consumed by the reference either (see the module doc).
                skips.push(h.clone());
            }
            if let Some(down) = &d.down {
                h = cl::conv(down, h);
            }
        }
        h = self.mid1.forward(h, cond.clone());
        h = self.mid2.forward(h, cond.clone());
        for u in &self.ups {
            let skip = skips.pop().expect("one skip per up stage");
            h = Tensor::cat(vec![h, skip], 2);
            h = u.res1.forward(h, cond.clone());
            h = u.res2.forward(h, cond.clone());
            h = cl::conv_transpose(&u.up, h);
        }
        cl::conv(&self.final_conv, self.final_block.forward(h))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: Tensor<3>, b: Tensor<3>, what: &str) {
        assert_eq!(a.dims(), b.dims(), "{what}: shapes");
        let (a, b): (Vec<f32>, Vec<f32>) = (a.into_data().try_to_vec().unwrap(), b.into_data().try_to_vec().unwrap());
        let worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
        assert!(worst < 1e-4, "{what}: channels-last differs from burn's NCL forward by {worst}");
    }

    #[test]
    fn channels_last_layers_equal_burns_ncl_layers() {
        let device = Device::flex();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        use rand::SeedableRng;
        let x = crate::engine::models::noise::tensor3(crate::engine::models::noise::randn(&mut rng, 3 * 12 * 16), [3, 12, 16], &device);
        let ncl = |t: Tensor<3>| t.swap_dims(1, 2);
        for (k, stride, pad) in [(3, 1, 1), (5, 1, 2), (1, 1, 0), (3, 2, 1)] {
            let conv = super::super::seeded_init(&device, 1, || {
                Conv1dConfig::new(16, 8, k).with_stride(stride).with_padding(PaddingConfig1d::Explicit(pad, pad)).init(&device)
            });
            close(cl::conv(&conv, x.clone()), ncl(conv.forward(ncl(x.clone()))), &format!("conv k{k} s{stride}"));
        }
        let up =
            super::super::seeded_init(&device, 2, || ConvTranspose1dConfig::new([16, 8], 4).with_stride(2).with_padding(1).init(&device));
        close(cl::conv_transpose(&up, x.clone()), ncl(up.forward(ncl(x.clone()))), "transposed conv");
        let mut norm = GroupNormConfig::new(4, 16).init(&device);
        norm.gamma = Some(burn::module::Param::from_tensor(Tensor::<1>::from_floats(
            (0..16).map(|i| 0.5 + i as f32 * 0.1).collect::<Vec<_>>().as_slice(),
            &device,
        )));
        norm.beta = Some(burn::module::Param::from_tensor(Tensor::<1>::from_floats(
            (0..16).map(|i| i as f32 * -0.05).collect::<Vec<_>>().as_slice(),
            &device,
        )));
        close(cl::group_norm(&norm, x.clone() * 3.0 + 1.0), ncl(norm.forward(ncl(x * 3.0 + 1.0))), "group norm");
    }

    #[test]
    fn one_exponential_mish_matches_burns_mish_and_its_gradient() {
        let device = Device::flex();
        let ad = device.clone().autodiff();
        let xs: Vec<f32> = (0..=400).map(|i| -40.0 + 0.2 * i as f32).collect();
        let x1 = Tensor::<1>::from_floats(xs.as_slice(), &ad).require_grad();
        let x2 = Tensor::<1>::from_floats(xs.as_slice(), &ad).require_grad();
        let (y1, y2) = (mish(x1.clone()), burn::tensor::activation::mish(x2.clone()));
        let g1 = y1.clone().sum().backward();
        let g2 = y2.clone().sum().backward();
        let v1: Vec<f32> = y1.into_data().try_to_vec().unwrap();
        let v2: Vec<f32> = y2.into_data().try_to_vec().unwrap();
        let d1: Vec<f32> = x1.grad(&g1).unwrap().into_data().try_to_vec().unwrap();
        let d2: Vec<f32> = x2.grad(&g2).unwrap().into_data().try_to_vec().unwrap();
        for i in 0..xs.len() {
            assert!((v1[i] - v2[i]).abs() <= 1e-5 * (1.0 + v2[i].abs()), "mish({}) = {} vs {}", xs[i], v1[i], v2[i]);
            assert!((d1[i] - d2[i]).abs() <= 1e-4, "mish'({}) = {} vs {}", xs[i], d1[i], d2[i]);
        }
    }

    #[test]
    fn paper_size_has_the_reference_parameter_count_and_shapes() {
        let device = Device::flex();
        let net = ConditionalUnet1d::new(&UnetConfig::default(), &device);
        assert_eq!(net.num_params(), 2_389_603);
        let x = Tensor::<3>::zeros([2, 60, 3], &device);
        let hist = Tensor::<3>::zeros([2, 10, 3], &device);
        let enc = net.encode(&Cond::tokens(hist)).unwrap();
        assert_eq!(enc.dims(), [2, 32]);
        let t = Tensor::<1>::from_floats([0.0, 0.5], &device);
        let v = net.forward(t, x, Some(enc));
        assert_eq!(v.dims(), [2, 60, 3]);
    }
}
