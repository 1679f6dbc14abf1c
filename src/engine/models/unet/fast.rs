//! A fused CPU inference path for the trained U-Net: the same function as
//! [`ConditionalUnet1d::forward`] (unit-tested against it), for sampling on the CPU.
//!
//! Why it exists: 1-step sampling of 10 trajectories is ~750 MFLOP, a few milliseconds of matrix
//! products, but through burn it is ~800 small tensor ops (slices, concatenations, reductions,
//! broadcasts), each allocating and walking memory, which cost 30–40 ms on burn-flex. Here the
//! weights are laid out once as (k·c_in × c_out) matrices, every convolution is one `gemm` of
//! unfolded rows, GroupNorm + Mish (+ the FiLM bias) is one pass, and the samples of a call
//! are split over the cores. Training stays on burn (autodiff); the LSTM history encoder, run
//! once per window, stays on burn too.

use burn::nn::conv::{Conv1d, ConvTranspose1d};
use burn::nn::{GroupNorm, Linear};
use burn::prelude::*;
use rayon::prelude::*;

use super::{sinusoid_freqs, ConditionalUnet1d, Conv1dBlock, Denoiser, ResBlock};

/// Sample positions (rows × horizon) per piece of a sampling call: a piece's activations stay
/// in cache (one piece per core was 15–25 % slower at 240 samples of H = 120, measured).
const CHUNK_POSITIONS: usize = 1920;

/// A tensor's values on the host. The fused path runs only on burn-flex, whose tensors always
/// read back; a failure there is a broken invariant, never an input error, so it stops loudly
/// instead of sampling from an empty buffer.
pub(super) fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    match t.into_data().convert::<f32>().try_to_vec::<f32>() {
        Ok(v) => v,
        Err(e) => panic!("fused U-Net: reading a tensor back from the device failed: {e:?}"),
    }
}

/// y = x·w + b with w (k × n) row-major.
struct Lin {
    w: Vec<f32>,
    b: Vec<f32>,
    k: usize,
    n: usize,
}

impl Lin {
    /// `x` (m × k) → (m × n).
    fn apply(&self, x: &[f32], m: usize) -> Vec<f32> {
        let (k, n) = (self.k, self.n);
        // The unsafe gemm below reads m×k values of x: a real check, not a debug one.
        assert_eq!(x.len(), m * k, "fused U-Net: input of {} values for a {m}×{k} product", x.len());
        assert_eq!(self.w.len(), k * n, "fused U-Net: weight of {} values for {k}×{n}", self.w.len());
        // Rows start as the bias (no zeroing pass first: the memset was ~8 % of a sampling step).
        let mut out = Vec::with_capacity(m * n);
        if self.b.is_empty() {
            out.resize(m * n, 0.0);
        } else {
            for _ in 0..m {
                out.extend_from_slice(&self.b);
            }
        }
        if m == 0 {
            return out;
        }
        // SAFETY: the pointers cover m×n, m×k and k×n row-major f32 buffers owned above.
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                out.as_mut_ptr(),
                1,
                n as isize,
                true,
                x.as_ptr(),
                1,
                k as isize,
                self.w.as_ptr(),
                1,
                n as isize,
                1.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
        out
    }

    fn linear(l: &Linear) -> Self {
        let [k, n] = l.weight.dims();
        Self { w: values(l.weight.val()), b: l.bias.as_ref().map(|b| values(b.val())).unwrap_or_default(), k, n }
    }

    /// Conv1d weight (c_out, c_in, k) → rows ordered tap-major: w[(j·c_in + c)·c_out + o].
    fn conv(conv: &Conv1d) -> Self {
        let [c_out, c_in, k] = conv.weight.dims();
        let src = values(conv.weight.val());
        let mut w = vec![0f32; k * c_in * c_out];
        for o in 0..c_out {
            for c in 0..c_in {
                for j in 0..k {
                    w[(j * c_in + c) * c_out + o] = src[(o * c_in + c) * k + j];
                }
            }
        }
        Self { w, b: conv.bias.as_ref().map(|b| values(b.val())).unwrap_or_default(), k: k * c_in, n: c_out }
    }

    /// ConvTranspose1d (kernel 4, stride 2, padding 1) weight (c_in, c_out, 4) → (3·c_in × 2·c_out):
    /// rows [x[m−1] | x[m] | x[m+1]], columns [output 2m | output 2m+1] (see `cl::conv_transpose`).
    fn conv_transpose(conv: &ConvTranspose1d) -> Self {
        let [c_in, c_out, _] = conv.weight.dims();
        let src = values(conv.weight.val());
        let tap = |j: usize, parity: usize| -> Option<usize> {
            match (j, parity) {
                (0, 0) => Some(3),
                (1, 0) => Some(1),
                (1, 1) => Some(2),
                (2, 1) => Some(0),
                _ => None,
            }
        };
        let mut w = vec![0f32; 3 * c_in * 2 * c_out];
        for j in 0..3 {
            for p in 0..2 {
                if let Some(kk) = tap(j, p) {
                    for c in 0..c_in {
                        for o in 0..c_out {
                            w[(j * c_in + c) * 2 * c_out + p * c_out + o] = src[(c * c_out + o) * 4 + kk];
                        }
                    }
                }
            }
        }
        let b = conv.bias.as_ref().map(|b| values(b.val())).map(|b| [b.clone(), b].concat()).unwrap_or_default();
        Self { w, b, k: 3 * c_in, n: 2 * c_out }
    }
}

/// Rows (b·l_out × k·c) of k taps each: row (s, o), tap j = x(s, stride·o + j − k/2), zero outside.
pub(super) fn unfold(x: &[f32], b: usize, l: usize, c: usize, k: usize, stride: usize) -> (Vec<f32>, usize) {
    let l_out = l.div_ceil(stride);
    let mut rows = vec![0f32; b * l_out * k * c];
    for s in 0..b {
        for o in 0..l_out {
            let dst = &mut rows[(s * l_out + o) * k * c..(s * l_out + o + 1) * k * c];
            for j in 0..k {
                let p = (stride * o + j) as isize - (k / 2) as isize;
                if p >= 0 && (p as usize) < l {
                    let p = p as usize;
                    dst[j * c..(j + 1) * c].copy_from_slice(&x[(s * l + p) * c..(s * l + p + 1) * c]);
                }
            }
        }
    }
    (rows, l_out)
}

/// e^x for x ≤ 20 to ~2 ulp (Cephes' polynomial), written so that the compiler vectorises it.
#[inline(always)]
pub(super) fn exp_small(x: f32) -> f32 {
    let x = x.clamp(-87.0, 20.0);
    let z = x * std::f32::consts::LOG2_E;
    // Round to nearest by the 1.5·2²³ trick (no libm call, vectorisable): the sum's low mantissa
    // bits hold n itself, so 2ⁿ is built with integer ops only. (`n as i32` is a saturating cast
    // that compiles to a scalar compare-and-move per lane and kept the loop from vectorising.)
    let shifted = z + 12_582_912.0;
    let n = shifted - 12_582_912.0;
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let mut p = 1.987_569_2e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 5.000_000_1e-1;
    let e = p * r * r + r + 1.0;
    e * f32::from_bits(shifted.to_bits().wrapping_sub(0x4B40_0000).wrapping_add(127) << 23)
}

#[inline(always)]
fn mish_kernel(v: &mut [f32]) {
    for x in v.iter_mut() {
        let e = exp_small(*x);
        let n = e * (e + 2.0);
        *x *= n / (n + 2.0);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn mish_avx2(v: &mut [f32]) {
    mish_kernel(v)
}

/// Whether the CPU runs the AVX2/FMA builds of the elementwise kernels.
pub(super) fn avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Mish in place (the same function as `super::mish`).
pub(super) fn mish_inplace(v: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if avx2_fma() {
        // SAFETY: the CPU has the features the function is compiled for (checked above).
        return unsafe { mish_avx2(v) };
    }
    mish_kernel(v)
}

struct Norm {
    gamma: Vec<f32>,
    beta: Vec<f32>,
    groups: usize,
    eps: f32,
}

impl Norm {
    fn new(n: &GroupNorm) -> Self {
        let c = n.num_channels;
        let gamma = n.gamma.as_ref().map(|g| values(g.val())).unwrap_or_else(|| vec![1.0; c]);
        let beta = n.beta.as_ref().map(|g| values(g.val())).unwrap_or_else(|| vec![0.0; c]);
        Self { gamma, beta, groups: n.num_groups, eps: n.epsilon as f32 }
    }

    /// GroupNorm → Mish (→ + film[s, c]) in place on (b·l × c) channels-last values.
    fn apply_mish(&self, y: &mut [f32], b: usize, l: usize, c: usize, film: Option<&[f32]>) {
        let cg = c / self.groups;
        let count = (l * cg) as f32;
        let mut csum = vec![0f32; c];
        let mut mean_c = vec![0f32; c];
        let mut scale = vec![0f32; c];
        let mut shift = vec![0f32; c];
        for s in 0..b {
            let ys = &mut y[s * l * c..(s + 1) * l * c];
            csum.iter_mut().for_each(|v| *v = 0.0);
            for row in ys.chunks_exact(c) {
                csum.iter_mut().zip(row).for_each(|(a, v)| *a += v);
            }
            for g in 0..self.groups {
                let m = csum[g * cg..(g + 1) * cg].iter().sum::<f32>() / count;
                mean_c[g * cg..(g + 1) * cg].iter_mut().for_each(|v| *v = m);
            }
            csum.iter_mut().for_each(|v| *v = 0.0);
            for row in ys.chunks_exact(c) {
                for ((a, v), m) in csum.iter_mut().zip(row).zip(&mean_c) {
                    *a += (v - m) * (v - m);
                }
            }
            for g in 0..self.groups {
                let var = csum[g * cg..(g + 1) * cg].iter().sum::<f32>() / count;
                let rstd = 1.0 / (var + self.eps).sqrt();
                for ch in g * cg..(g + 1) * cg {
                    scale[ch] = self.gamma[ch] * rstd;
                    shift[ch] = self.beta[ch] - mean_c[ch] * scale[ch];
                }
            }
            for row in ys.chunks_exact_mut(c) {
                row.iter_mut().zip(&scale).zip(&shift).for_each(|((v, a), d)| *v = *v * a + d);
            }
            mish_inplace(ys);
            if let Some(f) = film {
                let f = &f[s * c..(s + 1) * c];
                for row in ys.chunks_exact_mut(c) {
                    row.iter_mut().zip(f).for_each(|(v, e)| *v += e);
                }
            }
        }
    }
}

struct Block {
    conv: Lin,
    k: usize,
    norm: Norm,
}

impl Block {
    fn new(b: &Conv1dBlock) -> Self {
        Self { conv: Lin::conv(&b.conv), k: b.conv.kernel_size, norm: Norm::new(&b.norm) }
    }
    fn forward(&self, x: &[f32], b: usize, l: usize, c: usize, film: Option<&[f32]>) -> Vec<f32> {
        let (rows, _) = unfold(x, b, l, c, self.k, 1);
        let mut y = self.conv.apply(&rows, b * l);
        self.norm.apply_mish(&mut y, b, l, self.conv.n, film);
        y
    }
}

struct Res {
    block1: Block,
    block2: Block,
    cond: Lin,
    residual: Option<Lin>,
}

impl Res {
    fn new(r: &ResBlock) -> Self {
        Self {
            block1: Block::new(&r.block1),
            block2: Block::new(&r.block2),
            cond: Lin::linear(&r.cond),
            residual: r.residual.as_ref().map(Lin::conv),
        }
    }
    /// `cond_act` is Mish(cond), (b × cond_dim).
    fn forward(&self, x: &[f32], b: usize, l: usize, c: usize, cond_act: &[f32]) -> Vec<f32> {
        let film = self.cond.apply(cond_act, b);
        let h = self.block1.forward(x, b, l, c, Some(&film));
        let c_out = self.block1.conv.n;
        let mut h = self.block2.forward(&h, b, l, c_out, None);
        match &self.residual {
            Some(r) => h.iter_mut().zip(r.apply(x, b * l)).for_each(|(a, v)| *a += v),
            None => h.iter_mut().zip(x).for_each(|(a, v)| *a += v),
        }
        h
    }
    fn c_out(&self) -> usize {
        self.block1.conv.n
    }
}

/// The U-Net's weights laid out for [`FastUnet::forward_values`]; built once per trained model.
pub struct FastUnet {
    /// The burn network, for the LSTM encoder (once per window).
    net: ConditionalUnet1d,
    freqs: Vec<f32>,
    time_scale: f32,
    time1: Lin,
    time2: Lin,
    downs: Vec<(Res, Res, Option<Lin>)>,
    mid: [Res; 2],
    ups: Vec<(Res, Res, Lin)>,
    final_block: Block,
    final_conv: Lin,
}

impl FastUnet {
    pub fn new(net: &ConditionalUnet1d) -> Self {
        Self {
            net: net.clone(),
            freqs: sinusoid_freqs(net.dim),
            time_scale: net.time_scale as f32,
            time1: Lin::linear(&net.time1),
            time2: Lin::linear(&net.time2),
            downs: net.downs.iter().map(|d| (Res::new(&d.res1), Res::new(&d.res2), d.down.as_ref().map(Lin::conv))).collect(),
            mid: [Res::new(&net.mid1), Res::new(&net.mid2)],
            ups: net.ups.iter().map(|u| (Res::new(&u.res1), Res::new(&u.res2), Lin::conv_transpose(&u.up))).collect(),
            final_block: Block::new(&net.final_block),
            final_conv: Lin::conv(&net.final_conv),
        }
    }

    /// The network on plain values: t (b), x (b × h × f), encoding (b × E, empty for an
    /// unconditional net) → (b × h × f).
    /// The rows are split over the cores (every sample is independent).
    pub fn forward_values(&self, t: &[f32], x: &[f32], enc: &[f32], h: usize) -> Vec<f32> {
        let b = t.len();
        let f = self.final_conv.n;
        let e = if b == 0 { 0 } else { enc.len() / b };
        let parts = rayon::current_num_threads().clamp(1, b.max(1));
        let per = b.div_ceil(parts.max(1)).max(1).min((CHUNK_POSITIONS / h.max(1)).max(1));
        let chunks: Vec<Vec<f32>> = (0..b.div_ceil(per))
            .into_par_iter()
            .map(|i| {
                let (s0, s1) = (i * per, ((i + 1) * per).min(b));
                self.forward_chunk(&t[s0..s1], &x[s0 * h * f..s1 * h * f], &enc[s0 * e..s1 * e], h)
            })
            .collect();
        chunks.concat()
    }

    fn forward_chunk(&self, t: &[f32], x: &[f32], enc: &[f32], len: usize) -> Vec<f32> {
        let b = t.len();
        let half = self.freqs.len();
        let mut te = Vec::with_capacity(b * 2 * half);
        for &ti in t {
            let args: Vec<f32> = self.freqs.iter().map(|f| ti * self.time_scale * f).collect();
            te.extend(args.iter().map(|a| a.sin()));
            te.extend(args.iter().map(|a| a.cos()));
        }
        let mut te = self.time1.apply(&te, b);
        mish_inplace(&mut te);
        let te = self.time2.apply(&te, b);
        let e = enc.len() / b.max(1);
        let mut cond = Vec::with_capacity(b * (e + te.len() / b.max(1)));
        for s in 0..b {
            cond.extend_from_slice(&enc[s * e..(s + 1) * e]);
            cond.extend_from_slice(&te[s * self.time2.n..(s + 1) * self.time2.n]);
        }
        mish_inplace(&mut cond);

        let (mut h, mut l, mut c) = (x.to_vec(), len, self.final_conv.n);
        let mut skips = Vec::new();
        for (i, (r1, r2, down)) in self.downs.iter().enumerate() {
            h = r1.forward(&h, b, l, c, &cond);
            c = r1.c_out();
            h = r2.forward(&h, b, l, c, &cond);
            if i > 0 {
                skips.push((h.clone(), c));
            }
            if let Some(d) = down {
                let (rows, l_out) = unfold(&h, b, l, c, 3, 2);
                h = d.apply(&rows, b * l_out);
                l = l_out;
            }
        }
        for r in &self.mid {
            h = r.forward(&h, b, l, c, &cond);
        }
        for (r1, r2, up) in &self.ups {
            let (skip, cs) = skips.pop().expect("one skip per up stage");
            let mut cat = Vec::with_capacity(b * l * (c + cs));
            for (row, srow) in h.chunks_exact(c).zip(skip.chunks_exact(cs)) {
                cat.extend_from_slice(row);
                cat.extend_from_slice(srow);
            }
            c += cs;
            h = r1.forward(&cat, b, l, c, &cond);
            c = r1.c_out();
            h = r2.forward(&h, b, l, c, &cond);
            let (rows, _) = unfold(&h, b, l, c, 3, 1);
            h = up.apply(&rows, b * l);
            l *= 2;
        }
        let h = self.final_block.forward(&h, b, l, c, None);
        self.final_conv.apply(&h, b * l)
    }
}

impl Denoiser for FastUnet {
    fn encode(&self, cond: &super::Cond) -> Option<Tensor<2>> {
        self.net.encode(cond)
    }
    fn forward(&self, t: Tensor<1>, x: Tensor<3>, encoding: Option<Tensor<2>>) -> Tensor<3> {
        let [b, h, f] = x.dims();
        let device = x.device();
        let enc = encoding.map(values).unwrap_or_default();
        let y = self.forward_values(&values(t), &values(x), &enc, h);
        Tensor::from_data(TensorData::new(y, [b, h, f]), &device)
    }
    fn transition_dim(&self) -> usize {
        self.final_conv.n
    }
}

#[cfg(test)]
mod tests {
    use super::super::UnetConfig;
    use super::*;
    use rand::SeedableRng;

    /// One fused-vs-burn comparison: `lengths`, token counts per row (None: all 10).
    fn compare(cfg: UnetConfig, b: usize, h: usize, lengths: Option<Vec<usize>>, seed: u64) {
        let device = Device::flex();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let net = ConditionalUnet1d::new_seeded(&cfg, &device, 5);
        let fast = FastUnet::new(&net);
        let inp = super::super::TestInputs::random(&cfg, b, h, lengths, &mut rng);
        let x = crate::engine::models::noise::tensor3(inp.x.clone(), [b, h, cfg.transition_dim], &device);
        let cond = inp.cond(&cfg, &device);
        let t = Tensor::<1>::from_floats(inp.t.as_slice(), &device);
        let enc = net.encode(&cond);
        assert_eq!(enc.as_ref().map(|e| e.dims()[1]), (cfg.cond_dim() > 0).then_some(cfg.cond_dim()));
        let want = values(ConditionalUnet1d::forward(&net, t.clone(), x.clone(), enc.clone()));
        let got = values(Denoiser::forward(&fast, t, x, Denoiser::encode(&fast, &cond)));
        let (worst, scale) = super::super::worst_and_scale(&want, &got);
        assert!(scale > 1e-3 && worst <= 1e-4 * scale.max(1.0), "{cfg:?}: fused path differs by {worst} (outputs up to {scale})");
    }

    #[test]
    fn fused_path_computes_the_burn_forward() {
        compare(UnetConfig { dim: 16, ..UnetConfig::default() }, 5, 24, None, 11);
        compare(UnetConfig { dim: 8, kernel_size: 5, n_groups: 4, ..UnetConfig::default() }, 5, 24, None, 12);
    }

    #[test]
    fn fused_path_computes_the_burn_forward_for_every_domains_shape() {
        for (i, (_, cfg, b, h, lengths)) in super::super::domain_shapes().into_iter().enumerate() {
            compare(cfg, b, h, lengths, 21 + i as u64);
        }
    }

    #[test]
    fn padded_tokens_do_not_change_a_rows_encoding() {
        use super::super::Cond;
        let device = Device::flex();
        let cfg = UnetConfig { dim: 8, transition_dim: 2, global_dim: 3, ..UnetConfig::default() };
        let net = ConditionalUnet1d::new_seeded(&cfg, &device, 3);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let short = crate::engine::models::noise::randn(&mut rng, 5 * 3);
        let g = vec![0.1f32, -0.2, 0.3];
        let one = Cond {
            tokens: Some(crate::engine::models::noise::tensor3(short.clone(), [1, 5, 3], &device)),
            lengths: None,
            global: Some(Tensor::from_data(TensorData::new(g.clone(), [1, 3]), &device)),
        };
        let mut padded = short.clone();
        padded.extend(crate::engine::models::noise::randn(&mut rng, 27 * 3));
        let two = Cond {
            tokens: Some(crate::engine::models::noise::tensor3(padded, [1, 32, 3], &device)),
            lengths: Some(vec![5]),
            global: Some(Tensor::from_data(TensorData::new(g, [1, 3]), &device)),
        };
        let (a, b) = (values(net.encode(&one).unwrap()), values(net.encode(&two).unwrap()));
        assert_eq!(a.len(), 35);
        let (worst, _) = super::super::worst_and_scale(&a, &b);
        assert!(worst < 1e-6, "padding after the last token moved the encoding by {worst}");
        assert_eq!(&a[32..], &[0.1, -0.2, 0.3], "the global vector follows the LSTM state");
    }

    #[test]
    fn polynomial_exp_is_accurate() {
        for i in 0..=2000 {
            let x = -80.0 + i as f32 * 0.05;
            let (a, b) = (exp_small(x), x.exp());
            assert!((a - b).abs() <= 3e-7 * b, "exp({x}) = {a} vs {b}");
        }
    }
}
