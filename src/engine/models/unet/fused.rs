//! A fused CPU training path for the U-Net: forward with saved activations, the hand-written
//! backward of every layer, and Adam, on plain `f32` buffers.
//!
//! Why it exists: through burn's autodiff a training step is a graph of ~2,000 small tensor
//! ops, each allocating and walking memory; PyTorch's step on the same network was 1.6–3×
//! faster on 2 cores (issue 9). Here every convolution is one `gemm` of unfolded rows (as in
//! the fused sampler), GroupNorm + Mish + FiLM are one pass each way, and the batch is split
//! over the cores (each part computes its own gradients; they are summed).
//!
//! The parameters live in one flat vector in burn's layout and visit order
//! ([`FlatParams`]), so Adam, the EMA and checkpoints are loops over one slice and the weights
//! go back into the burn module with one mapper. Each layer holds an index map from its fused
//! weight matrix into that vector: packing is a gather, the weight gradient a scatter-add.
//! burn's autodiff stays the reference this path is tested against (every parameter's
//! gradient, unit tests below) and the training path on GPU devices.

use std::collections::HashMap;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::prelude::*;
use rayon::prelude::*;

use super::fast::{avx2_fma, exp_small, mish_inplace, unfold, values};
use super::{sinusoid_freqs, ConditionalUnet1d};

/// dst (m × n) (+)= a (m × k) · b (k × n); each operand with its own (row, column) strides.
#[allow(clippy::too_many_arguments)]
fn mm(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    d_rs: usize,
    a: &[f32],
    a_rs: usize,
    a_cs: usize,
    b: &[f32],
    b_rs: usize,
    b_cs: usize,
    accumulate: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                dst[i * d_rs..i * d_rs + n].iter_mut().for_each(|v| *v = 0.0);
            }
        }
        return;
    }
    // The unsafe gemm reads and writes by these strides: real bounds checks, not debug ones.
    assert!((m - 1) * d_rs + n <= dst.len(), "fused training: destination of {} values for {m}×{n} (row stride {d_rs})", dst.len());
    assert!((m - 1) * a_rs + (k - 1) * a_cs < a.len(), "fused training: left operand of {} values for {m}×{k}", a.len());
    assert!((k - 1) * b_rs + (n - 1) * b_cs < b.len(), "fused training: right operand of {} values for {k}×{n}", b.len());
    // SAFETY: the three buffers cover every index the strides reach (asserted above); dst does
    // not alias a or b (distinct borrows).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            d_rs as isize,
            accumulate,
            a.as_ptr(),
            a_cs as isize,
            a_rs as isize,
            b.as_ptr(),
            b_cs as isize,
            b_rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// The network's float parameters as one vector, in burn's layout and visit order, with each
/// parameter's offset and shape by its module path (e.g. `downs.0.res1.block1.conv.weight`).
#[derive(Clone)]
pub struct FlatParams {
    pub values: Vec<f32>,
    index: HashMap<String, (usize, Vec<usize>)>,
}

struct Collect {
    stack: Vec<String>,
    values: Vec<f32>,
    index: HashMap<String, (usize, Vec<usize>)>,
}

impl ModuleVisitor for Collect {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.stack.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.stack.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let v = param.val();
        let dims = v.dims().to_vec();
        let path = self.stack.iter().filter(|s| !s.is_empty()).cloned().collect::<Vec<_>>().join(".");
        self.index.insert(path, (self.values.len(), dims));
        self.values.extend(values(v));
    }
}

struct Write<'a> {
    values: &'a [f32],
    pos: usize,
}

impl ModuleMapper for Write<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (values, pos) = (self.values, &mut self.pos);
        param.map(|t| {
            let shape = t.shape();
            let n = shape.num_elements();
            let out = Tensor::from_data(TensorData::new(values[*pos..*pos + n].to_vec(), shape), &t.device());
            *pos += n;
            out
        })
    }
}

impl FlatParams {
    pub fn of(net: &ConditionalUnet1d) -> Self {
        let mut c = Collect { stack: Vec::new(), values: Vec::new(), index: HashMap::new() };
        net.visit(&mut c);
        Self { values: c.values, index: c.index }
    }

    /// `net` with its parameters replaced by `values` (same structure, visit order).
    pub fn write_into(values: &[f32], net: ConditionalUnet1d) -> ConditionalUnet1d {
        let mut w = Write { values, pos: 0 };
        let net = net.map(&mut w);
        assert_eq!(w.pos, values.len(), "fused training: parameter count differs from the module's");
        net
    }

    fn get(&self, path: &str) -> (usize, &[usize]) {
        match self.index.get(path) {
            Some((o, d)) => (*o, d),
            None => panic!("fused training: the U-Net has no parameter {path:?} (known: {:?})", {
                let mut k: Vec<_> = self.index.keys().collect();
                k.sort();
                k
            }),
        }
    }
    fn has(&self, path: &str) -> bool {
        self.index.contains_key(path)
    }
}

const NONE: u32 = u32::MAX;

/// A weight matrix (k × n, row-major) and bias (n) in the fused layout, with where each entry
/// comes from in the flat parameters (NONE: a structural zero).
struct Mat {
    w: Vec<f32>,
    b: Vec<f32>,
    wmap: Vec<u32>,
    bmap: Vec<u32>,
    k: usize,
    n: usize,
    /// Where its gradient (w, then b) lives in the fused gradient vector.
    goff: usize,
}

impl Mat {
    fn new(wmap: Vec<u32>, bmap: Vec<u32>, k: usize, n: usize) -> Self {
        Self { w: vec![0.0; wmap.len()], b: vec![0.0; bmap.len()], wmap, bmap, k, n, goff: 0 }
    }
    fn bias_map(p: &FlatParams, path: &str, n: usize) -> Vec<u32> {
        let key = format!("{path}.bias");
        if !p.has(&key) {
            return vec![];
        }
        let (o, _) = p.get(&key);
        (0..n).map(|i| (o + i) as u32).collect()
    }
    /// burn's Linear: weight (d_in, d_out), already row-major k × n.
    fn linear(p: &FlatParams, path: &str) -> Self {
        let (o, d) = p.get(&format!("{path}.weight"));
        let (k, n) = (d[0], d[1]);
        Self::new((0..k * n).map(|i| (o + i) as u32).collect(), Self::bias_map(p, path, n), k, n)
    }
    /// Conv1d (c_out, c_in, k) → rows tap-major: fused[(j·c_in + c)·c_out + o] (as the sampler's).
    fn conv(p: &FlatParams, path: &str) -> Self {
        let (off, d) = p.get(&format!("{path}.weight"));
        let (c_out, c_in, k) = (d[0], d[1], d[2]);
        let mut map = vec![NONE; k * c_in * c_out];
        for o in 0..c_out {
            for c in 0..c_in {
                for j in 0..k {
                    map[(j * c_in + c) * c_out + o] = (off + (o * c_in + c) * k + j) as u32;
                }
            }
        }
        Self::new(map, Self::bias_map(p, path, c_out), k * c_in, c_out)
    }
    /// ConvTranspose1d (c_in, c_out, 4), stride 2, padding 1 → (3·c_in × 2·c_out): rows
    /// [x[m−1] | x[m] | x[m+1]], columns [output 2m | output 2m+1] (see `cl::conv_transpose`).
    fn conv_transpose(p: &FlatParams, path: &str) -> Self {
        let (off, d) = p.get(&format!("{path}.weight"));
        let (c_in, c_out) = (d[0], d[1]);
        let tap = |j: usize, parity: usize| -> Option<usize> {
            match (j, parity) {
                (0, 0) => Some(3),
                (1, 0) => Some(1),
                (1, 1) => Some(2),
                (2, 1) => Some(0),
                _ => None,
            }
        };
        let mut map = vec![NONE; 3 * c_in * 2 * c_out];
        for j in 0..3 {
            for par in 0..2 {
                if let Some(kk) = tap(j, par) {
                    for c in 0..c_in {
                        for o in 0..c_out {
                            map[(j * c_in + c) * 2 * c_out + par * c_out + o] = (off + (c * c_out + o) * 4 + kk) as u32;
                        }
                    }
                }
            }
        }
        let b = Self::bias_map(p, path, c_out);
        let bmap = if b.is_empty() { b } else { [b.clone(), b].concat() };
        Self::new(map, bmap, 3 * c_in, 2 * c_out)
    }
    /// Several matrices side by side (the LSTM's four gates): columns [a | b | …].
    fn side_by_side(parts: Vec<Mat>) -> Self {
        let k = parts[0].k;
        let n: usize = parts.iter().map(|m| m.n).sum();
        let mut wmap = vec![NONE; k * n];
        let mut bmap = Vec::new();
        let mut col = 0;
        for m in &parts {
            assert_eq!(m.k, k);
            for r in 0..k {
                wmap[r * n + col..r * n + col + m.n].copy_from_slice(&m.wmap[r * m.n..(r + 1) * m.n]);
            }
            bmap.extend_from_slice(&m.bmap);
            col += m.n;
        }
        Self::new(wmap, bmap, k, n)
    }

    fn gather(&mut self, p: &[f32]) {
        for (w, &i) in self.w.iter_mut().zip(&self.wmap) {
            *w = if i == NONE { 0.0 } else { p[i as usize] };
        }
        for (b, &i) in self.b.iter_mut().zip(&self.bmap) {
            *b = p[i as usize];
        }
    }

    /// x (m × k) · w + b → (m × n).
    fn forward(&self, x: &[f32], m: usize) -> Vec<f32> {
        assert_eq!(x.len(), m * self.k, "fused training: input of {} values for {m}×{}", x.len(), self.k);
        let mut out = vec![0f32; m * self.n];
        if !self.b.is_empty() {
            for row in out.chunks_exact_mut(self.n) {
                row.copy_from_slice(&self.b);
            }
        }
        mm(m, self.n, self.k, &mut out, self.n, x, self.k, 1, &self.w, self.n, 1, true);
        out
    }

    /// Given the input x (m × k) and dy (m × n): adds the weight and bias gradients into the
    /// fused gradient vector `gf` and returns dx = dy · wᵀ (unless `need_dx` is false).
    fn backward(&self, x: &[f32], dy: &[f32], m: usize, gf: &mut [f32], need_dx: bool) -> Vec<f32> {
        let (k, n) = (self.k, self.n);
        // gw += xᵀ dy: xᵀ (k × m) has row stride 1, column stride k.
        mm(k, n, m, &mut gf[self.goff..self.goff + k * n], n, x, 1, k, dy, n, 1, true);
        if !self.bmap.is_empty() {
            let gb = &mut gf[self.goff + k * n..self.goff + k * n + n];
            for row in dy.chunks_exact(n) {
                gb.iter_mut().zip(row).for_each(|(a, v)| *a += v);
            }
        }
        if !need_dx {
            return Vec::new();
        }
        let mut dx = vec![0f32; m * k];
        // dx = dy · wᵀ: wᵀ (n × k) has row stride 1, column stride n.
        mm(m, k, n, &mut dx, k, dy, n, 1, &self.w, 1, n, false);
        dx
    }

    fn grad_len(&self) -> usize {
        self.wmap.len() + self.bmap.len()
    }
}

/// Adds the gradient of unfolded rows back onto their source positions (the adjoint of `unfold`).
fn fold(du: &[f32], b: usize, l: usize, c: usize, k: usize, stride: usize) -> Vec<f32> {
    let l_out = l.div_ceil(stride);
    let mut dx = vec![0f32; b * l * c];
    for s in 0..b {
        for o in 0..l_out {
            let src = &du[(s * l_out + o) * k * c..(s * l_out + o + 1) * k * c];
            for j in 0..k {
                let p = (stride * o + j) as isize - (k / 2) as isize;
                if p >= 0 && (p as usize) < l {
                    let p = p as usize;
                    dx[(s * l + p) * c..(s * l + p + 1) * c].iter_mut().zip(&src[j * c..(j + 1) * c]).for_each(|(a, v)| *a += v);
                }
            }
        }
    }
    dx
}

/// Mish's slope at z: d/dz z·tanh(softplus z) = tanh(sp) + z·(1 − tanh²(sp))·σ(z).
/// Above 20 the capped exponential makes tanh(sp) exactly 1 in f32, so the slope is 1 there
/// as for burn's (whose capped branch has no gradient): no branch needed.
#[inline(always)]
fn mish_slope(z: f32) -> f32 {
    let e = exp_small(z);
    let n = e * (e + 2.0);
    let tsp = n / (n + 2.0);
    tsp + z * (1.0 - tsp * tsp) * (e / (1.0 + e))
}

#[inline(always)]
fn mish_bwd_kernel(z: &[f32], dy: &mut [f32]) {
    dy.iter_mut().zip(z).for_each(|(d, &z)| *d *= mish_slope(z));
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn mish_bwd_avx2(z: &[f32], dy: &mut [f32]) {
    mish_bwd_kernel(z, dy)
}

/// Mish(z), keeping z for the backward (the sampler's vectorised kernel).
fn mish_fwd(z: &[f32]) -> Vec<f32> {
    let mut out = z.to_vec();
    mish_inplace(&mut out);
    out
}

/// dz = dy · mish'(z).
fn mish_bwd(z: &[f32], dy: &[f32]) -> Vec<f32> {
    let mut d = dy.to_vec();
    #[cfg(target_arch = "x86_64")]
    if avx2_fma() {
        // SAFETY: the CPU has the features the function is compiled for (checked).
        unsafe { mish_bwd_avx2(z, &mut d) };
        return d;
    }
    mish_bwd_kernel(z, &mut d);
    d
}

struct Norm {
    gamma: Vec<u32>,
    beta: Vec<u32>,
    /// The current γ and β (gathered by [`FusedUnet::load`]).
    gv: Vec<f32>,
    bv: Vec<f32>,
    groups: usize,
    eps: f32,
    /// Where dγ, then dβ, live in the fused gradient vector.
    goff: usize,
}

/// Conv → GroupNorm → Mish (→ + FiLM bias), on (b·l × c) channels-last values.
struct Block {
    conv: Mat,
    k: usize,
    norm: Norm,
}

struct BlockCache {
    u: Vec<f32>,
    xhat: Vec<f32>,
    z: Vec<f32>,
    rstd: Vec<f32>,
}

impl Block {
    fn new(p: &FlatParams, path: &str, groups: usize, eps: f32) -> Self {
        let conv = Mat::conv(p, &format!("{path}.conv"));
        let k = conv.k / p.get(&format!("{path}.conv.weight")).1[1];
        let c = conv.n;
        let idx = |name: &str| -> Vec<u32> {
            let (o, _) = p.get(&format!("{path}.norm.{name}"));
            (0..c).map(|i| (o + i) as u32).collect()
        };
        Self { conv, k, norm: Norm { gamma: idx("gamma"), beta: idx("beta"), gv: vec![0.0; c], bv: vec![0.0; c], groups, eps, goff: 0 } }
    }

    /// Per-channel statistics reduced to their group: out[ch] = Σ over ch's group of v / count.
    fn group_mean(&self, v: &[f32], count: f32, out: &mut [f32]) {
        let cg = v.len() / self.norm.groups;
        for g in 0..self.norm.groups {
            let m = v[g * cg..(g + 1) * cg].iter().sum::<f32>() / count;
            out[g * cg..(g + 1) * cg].iter_mut().for_each(|o| *o = m);
        }
    }

    fn forward(&self, x: &[f32], b: usize, l: usize, c_in: usize, film: Option<&[f32]>) -> (Vec<f32>, BlockCache) {
        let (u, _) = unfold(x, b, l, c_in, self.k, 1);
        let y = self.conv.forward(&u, b * l);
        let c = self.conv.n;
        let count = (l * (c / self.norm.groups)) as f32;
        let (gamma, beta) = (&self.norm.gv, &self.norm.bv);
        let mut xhat = vec![0f32; y.len()];
        let mut z = vec![0f32; y.len()];
        let mut rstd = vec![0f32; b * c];
        let (mut acc, mut mean) = (vec![0f32; c], vec![0f32; c]);
        for s in 0..b {
            let ys = &y[s * l * c..(s + 1) * l * c];
            acc.iter_mut().for_each(|v| *v = 0.0);
            for row in ys.chunks_exact(c) {
                acc.iter_mut().zip(row).for_each(|(a, v)| *a += v);
            }
            self.group_mean(&acc, count, &mut mean);
            acc.iter_mut().for_each(|v| *v = 0.0);
            for row in ys.chunks_exact(c) {
                acc.iter_mut().zip(row).zip(&mean).for_each(|((a, v), m)| *a += (v - m) * (v - m));
            }
            let r = &mut rstd[s * c..(s + 1) * c];
            self.group_mean(&acc, count, r);
            r.iter_mut().for_each(|v| *v = 1.0 / (*v + self.norm.eps).sqrt());
            let xs = &mut xhat[s * l * c..(s + 1) * l * c];
            let zs = &mut z[s * l * c..(s + 1) * l * c];
            for ((row, xr), zr) in ys.chunks_exact(c).zip(xs.chunks_exact_mut(c)).zip(zs.chunks_exact_mut(c)) {
                for ch in 0..c {
                    let xh = (row[ch] - mean[ch]) * r[ch];
                    xr[ch] = xh;
                    zr[ch] = xh * gamma[ch] + beta[ch];
                }
            }
        }
        let mut out = mish_fwd(&z);
        if let Some(f) = film {
            for s in 0..b {
                for row in out[s * l * c..(s + 1) * l * c].chunks_exact_mut(c) {
                    row.iter_mut().zip(&f[s * c..(s + 1) * c]).for_each(|(v, e)| *v += e);
                }
            }
        }
        (out, BlockCache { u, xhat, z, rstd })
    }

    /// dout (b·l × c) → dx (b·l × c_in); parameter gradients into the fused vector `gf`.
    fn backward(&self, cache: &BlockCache, dout: &[f32], b: usize, l: usize, c_in: usize, gf: &mut [f32]) -> Vec<f32> {
        let c = self.conv.n;
        let count = (l * (c / self.norm.groups)) as f32;
        let gamma = &self.norm.gv;
        let dz = mish_bwd(&cache.z, dout);
        let mut dy = vec![0f32; dz.len()];
        let (mut sdz, mut sdzx) = (vec![0f32; c], vec![0f32; c]);
        let (mut m1, mut m2) = (vec![0f32; c], vec![0f32; c]);
        for s in 0..b {
            let (dzs, xs) = (&dz[s * l * c..(s + 1) * l * c], &cache.xhat[s * l * c..(s + 1) * l * c]);
            sdz.iter_mut().for_each(|v| *v = 0.0);
            sdzx.iter_mut().for_each(|v| *v = 0.0);
            for (dr, xr) in dzs.chunks_exact(c).zip(xs.chunks_exact(c)) {
                for ch in 0..c {
                    sdz[ch] += dr[ch];
                    sdzx[ch] += dr[ch] * xr[ch];
                }
            }
            {
                let (gg, gb) = gf[self.norm.goff..self.norm.goff + 2 * c].split_at_mut(c);
                gg.iter_mut().zip(&sdzx).for_each(|(a, v)| *a += v);
                gb.iter_mut().zip(&sdz).for_each(|(a, v)| *a += v);
            }
            // dx̂ = dz·γ; its group means m1 = ⟨dx̂⟩ and m2 = ⟨dx̂·x̂⟩.
            sdz.iter_mut().zip(gamma).for_each(|(v, g)| *v *= g);
            sdzx.iter_mut().zip(gamma).for_each(|(v, g)| *v *= g);
            self.group_mean(&sdz, count, &mut m1);
            self.group_mean(&sdzx, count, &mut m2);
            let r = &cache.rstd[s * c..(s + 1) * c];
            let dys = &mut dy[s * l * c..(s + 1) * l * c];
            for ((dr, xr), yr) in dzs.chunks_exact(c).zip(xs.chunks_exact(c)).zip(dys.chunks_exact_mut(c)) {
                for ch in 0..c {
                    yr[ch] = r[ch] * (dr[ch] * gamma[ch] - m1[ch] - xr[ch] * m2[ch]);
                }
            }
        }
        let du = self.conv.backward(&cache.u, &dy, b * l, gf, true);
        fold(&du, b, l, c_in, self.k, 1)
    }
}

/// block1 → + Linear(Mish(cond)) → block2 → + residual.
struct Res {
    block1: Block,
    block2: Block,
    cond: Mat,
    residual: Option<Mat>,
}

struct ResCache {
    x: Vec<f32>,
    c1: BlockCache,
    c2: BlockCache,
}

impl Res {
    fn new(p: &FlatParams, path: &str, groups: usize, eps: f32) -> Self {
        let residual = p.has(&format!("{path}.residual.weight")).then(|| Mat::conv(p, &format!("{path}.residual")));
        Self {
            block1: Block::new(p, &format!("{path}.block1"), groups, eps),
            block2: Block::new(p, &format!("{path}.block2"), groups, eps),
            cond: Mat::linear(p, &format!("{path}.cond")),
            residual,
        }
    }
    fn mats(&mut self) -> Vec<&mut Mat> {
        let mut v = vec![&mut self.block1.conv, &mut self.block2.conv, &mut self.cond];
        if let Some(r) = &mut self.residual {
            v.push(r);
        }
        v
    }
    fn c_out(&self) -> usize {
        self.block1.conv.n
    }
    fn forward(&self, x: Vec<f32>, b: usize, l: usize, c_in: usize, cond_act: &[f32]) -> (Vec<f32>, ResCache) {
        let film = self.cond.forward(cond_act, b);
        let (h1, c1) = self.block1.forward(&x, b, l, c_in, Some(&film));
        let (mut h, c2) = self.block2.forward(&h1, b, l, self.c_out(), None);
        match &self.residual {
            Some(r) => h.iter_mut().zip(r.forward(&x, b * l)).for_each(|(a, v)| *a += v),
            None => h.iter_mut().zip(&x).for_each(|(a, v)| *a += v),
        }
        (h, ResCache { x, c1, c2 })
    }
    #[allow(clippy::too_many_arguments)]
    fn backward(
        &self,
        cache: &ResCache,
        dout: &[f32],
        b: usize,
        l: usize,
        c_in: usize,
        cond_act: &[f32],
        dcond: &mut [f32],
        grads: &mut [f32],
    ) -> Vec<f32> {
        let c = self.c_out();
        let dh1 = self.block2.backward(&cache.c2, dout, b, l, c, grads);
        let mut dfilm = vec![0f32; b * c];
        for s in 0..b {
            for row in dh1[s * l * c..(s + 1) * l * c].chunks_exact(c) {
                dfilm[s * c..(s + 1) * c].iter_mut().zip(row).for_each(|(a, v)| *a += v);
            }
        }
        let dca = self.cond.backward(cond_act, &dfilm, b, grads, true);
        dcond.iter_mut().zip(&dca).for_each(|(a, v)| *a += v);
        let mut dx = self.block1.backward(&cache.c1, &dh1, b, l, c_in, grads);
        match &self.residual {
            Some(r) => dx.iter_mut().zip(r.backward(&cache.x, dout, b * l, grads, true)).for_each(|(a, v)| *a += v),
            None => dx.iter_mut().zip(dout).for_each(|(a, v)| *a += v),
        }
        dx
    }
}

/// The LSTM history encoder, the four gates side by side (i, f, o, g).
struct Lstm {
    wx: Mat,
    wh: Mat,
    hidden: usize,
}

struct LstmCache {
    /// Per time step: input rows (b × d_in), previous h and c, gates (b × 4H), tanh(c).
    steps: Vec<(Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>)>,
    last: Vec<usize>,
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp_small(-x))
}

impl Lstm {
    fn new(p: &FlatParams) -> Option<Self> {
        if !p.has("lstm.input_gate.input_transform.weight") {
            return None;
        }
        let gates = ["input_gate", "forget_gate", "output_gate", "cell_gate"];
        let wx = Mat::side_by_side(gates.iter().map(|g| Mat::linear(p, &format!("lstm.{g}.input_transform"))).collect());
        let wh = Mat::side_by_side(gates.iter().map(|g| Mat::linear(p, &format!("lstm.{g}.hidden_transform"))).collect());
        let hidden = wh.k;
        Some(Self { wx, wh, hidden })
    }

    /// tokens (b × t × d_in), oldest first; the hidden state after each row's last valid token.
    fn forward(&self, tokens: &[f32], b: usize, t: usize, lengths: Option<&[usize]>) -> (Vec<f32>, LstmCache) {
        let (hd, d_in) = (self.hidden, self.wx.k);
        let last: Vec<usize> = (0..b).map(|r| lengths.map_or(t, |l| l[r]).clamp(1, t) - 1).collect();
        let mut h = vec![0f32; b * hd];
        let mut c = vec![0f32; b * hd];
        let mut out = vec![0f32; b * hd];
        let mut steps = Vec::with_capacity(t);
        for ti in 0..t {
            let mut xt = vec![0f32; b * d_in];
            for r in 0..b {
                xt[r * d_in..(r + 1) * d_in].copy_from_slice(&tokens[(r * t + ti) * d_in..(r * t + ti + 1) * d_in]);
            }
            let mut gates = self.wx.forward(&xt, b);
            gates.iter_mut().zip(self.wh.forward(&h, b)).for_each(|(a, v)| *a += v);
            let mut c_new = vec![0f32; b * hd];
            let mut tc = vec![0f32; b * hd];
            let mut h_new = vec![0f32; b * hd];
            for r in 0..b {
                let gr = &mut gates[r * 4 * hd..(r + 1) * 4 * hd];
                for j in 0..hd {
                    gr[j] = sigmoid(gr[j]);
                    gr[hd + j] = sigmoid(gr[hd + j]);
                    gr[2 * hd + j] = sigmoid(gr[2 * hd + j]);
                    gr[3 * hd + j] = gr[3 * hd + j].tanh();
                    let cv = gr[hd + j] * c[r * hd + j] + gr[j] * gr[3 * hd + j];
                    c_new[r * hd + j] = cv;
                    tc[r * hd + j] = cv.tanh();
                    h_new[r * hd + j] = gr[2 * hd + j] * tc[r * hd + j];
                }
                if last[r] == ti {
                    out[r * hd..(r + 1) * hd].copy_from_slice(&h_new[r * hd..(r + 1) * hd]);
                }
            }
            steps.push((xt, std::mem::replace(&mut h, h_new), std::mem::replace(&mut c, c_new), gates, tc));
        }
        (out, LstmCache { steps, last })
    }

    fn backward(&self, cache: &LstmCache, dout: &[f32], b: usize, grads: &mut [f32]) {
        let hd = self.hidden;
        let mut dh = vec![0f32; b * hd];
        let mut dc = vec![0f32; b * hd];
        for (ti, (xt, h_prev, c_prev, gates, tc)) in cache.steps.iter().enumerate().rev() {
            for r in 0..b {
                if cache.last[r] == ti {
                    dh[r * hd..(r + 1) * hd].iter_mut().zip(&dout[r * hd..(r + 1) * hd]).for_each(|(a, v)| *a += v);
                }
            }
            let mut dpre = vec![0f32; b * 4 * hd];
            for r in 0..b {
                let g = &gates[r * 4 * hd..(r + 1) * 4 * hd];
                let d = &mut dpre[r * 4 * hd..(r + 1) * 4 * hd];
                for j in 0..hd {
                    let at = r * hd + j;
                    let (i, f, o, gg) = (g[j], g[hd + j], g[2 * hd + j], g[3 * hd + j]);
                    let dcv = dc[at] + dh[at] * o * (1.0 - tc[at] * tc[at]);
                    d[j] = dcv * gg * i * (1.0 - i);
                    d[hd + j] = dcv * c_prev[at] * f * (1.0 - f);
                    d[2 * hd + j] = dh[at] * tc[at] * o * (1.0 - o);
                    d[3 * hd + j] = dcv * i * (1.0 - gg * gg);
                    dc[at] = dcv * f;
                }
            }
            self.wx.backward(xt, &dpre, b, grads, false);
            dh = self.wh.backward(h_prev, &dpre, b, grads, true);
        }
    }
}

/// One batch's inputs, host-side: t (b), x (b × h × f), tokens (b × t × d_in) with optional
/// lengths, global (b × g).
pub struct Batch<'a> {
    pub t: &'a [f32],
    pub x: &'a [f32],
    pub h: usize,
    pub tokens: &'a [f32],
    pub n_tokens: usize,
    pub lengths: Option<&'a [usize]>,
    pub global: &'a [f32],
}

/// How many parts a training batch is cut into, each on its own core when there are that many.
/// Fixed, not the core count: the gradient's float sums (over a part's windows, then over the
/// parts) then do not depend on the machine or on how many models train side by side, so a
/// seed gives the same weights everywhere. Two is this project's 2-core machine; more parts
/// would use more cores and change every trained weight in its last bits.
const PARTS: usize = 2;

/// The U-Net for fused training: layers that read the flat parameters.
pub struct FusedUnet {
    freqs: Vec<f32>,
    time_scale: f32,
    time1: Mat,
    time2: Mat,
    lstm: Option<Lstm>,
    global_dim: usize,
    downs: Vec<(Res, Res, Option<Mat>)>,
    mid: [Res; 2],
    ups: Vec<(Res, Res, Mat)>,
    final_block: Block,
    final_conv: Mat,
    transition_dim: usize,
    n_params: usize,
    /// For each entry of the fused gradient vector, its flat parameter (NONE: a structural zero).
    fmap: Vec<u32>,
}

impl FusedUnet {
    /// The layer structure of `net` over the flat parameters `p` (taken from the same net).
    pub fn new(net: &ConditionalUnet1d, p: &FlatParams) -> Self {
        let (groups, eps) = (net.final_block.norm.num_groups, net.final_block.norm.epsilon as f32);
        let res = |path: String| Res::new(p, &path, groups, eps);
        let downs = (0..net.downs.len())
            .map(|i| {
                (
                    res(format!("downs.{i}.res1")),
                    res(format!("downs.{i}.res2")),
                    net.downs[i].down.as_ref().map(|_| Mat::conv(p, &format!("downs.{i}.down"))),
                )
            })
            .collect();
        let ups = (0..net.ups.len())
            .map(|i| (res(format!("ups.{i}.res1")), res(format!("ups.{i}.res2")), Mat::conv_transpose(p, &format!("ups.{i}.up"))))
            .collect();
        let final_conv = Mat::conv(p, "final_conv");
        let mut net = Self {
            freqs: sinusoid_freqs(net.dim),
            time_scale: net.time_scale as f32,
            time1: Mat::linear(p, "time1"),
            time2: Mat::linear(p, "time2"),
            lstm: Lstm::new(p),
            global_dim: net.global_dim,
            downs,
            mid: [res("mid1".into()), res("mid2".into())],
            ups,
            final_block: Block::new(p, "final_block", groups, eps),
            transition_dim: final_conv.n,
            final_conv,
            n_params: p.values.len(),
            fmap: Vec::new(),
        };
        // Lay the fused gradient vector out: every matrix (w, b), then every norm (γ, β).
        let mut fmap = Vec::new();
        for m in net.mats() {
            m.goff = fmap.len();
            fmap.extend_from_slice(&m.wmap);
            fmap.extend_from_slice(&m.bmap);
            debug_assert_eq!(fmap.len() - m.goff, m.grad_len());
        }
        for nrm in net.norms() {
            nrm.goff = fmap.len();
            fmap.extend_from_slice(&nrm.gamma);
            fmap.extend_from_slice(&nrm.beta);
        }
        net.fmap = fmap;
        net
    }

    fn norms(&mut self) -> Vec<&mut Norm> {
        let mut v: Vec<&mut Norm> = vec![&mut self.final_block.norm];
        for (a, b, _) in &mut self.downs {
            v.push(&mut a.block1.norm);
            v.push(&mut a.block2.norm);
            v.push(&mut b.block1.norm);
            v.push(&mut b.block2.norm);
        }
        for r in &mut self.mid {
            v.push(&mut r.block1.norm);
            v.push(&mut r.block2.norm);
        }
        for (a, b, _) in &mut self.ups {
            v.push(&mut a.block1.norm);
            v.push(&mut a.block2.norm);
            v.push(&mut b.block1.norm);
            v.push(&mut b.block2.norm);
        }
        v
    }

    /// Fused-layout gradients → the flat parameters' (scatter-add over the index maps).
    fn scatter(&self, gf: &[f32]) -> Vec<f32> {
        let mut grads = vec![0f32; self.n_params];
        for (g, &i) in gf.iter().zip(&self.fmap) {
            if i != NONE {
                grads[i as usize] += g;
            }
        }
        grads
    }

    fn mats(&mut self) -> Vec<&mut Mat> {
        let mut v: Vec<&mut Mat> = vec![&mut self.time1, &mut self.time2, &mut self.final_block.conv, &mut self.final_conv];
        if let Some(l) = &mut self.lstm {
            v.push(&mut l.wx);
            v.push(&mut l.wh);
        }
        for (a, b, d) in &mut self.downs {
            v.extend(a.mats());
            v.extend(b.mats());
            if let Some(d) = d {
                v.push(d);
            }
        }
        for r in &mut self.mid {
            v.extend(r.mats());
        }
        for (a, b, u) in &mut self.ups {
            v.extend(a.mats());
            v.extend(b.mats());
            v.push(u);
        }
        v
    }

    /// Packs the current parameters into the fused weight matrices (once per step).
    pub fn load(&mut self, p: &[f32]) {
        assert_eq!(p.len(), self.n_params, "fused training: parameter vector of the wrong size");
        for m in self.mats() {
            m.gather(p);
        }
        for n in self.norms() {
            n.gv = n.gamma.iter().map(|&i| p[i as usize]).collect();
            n.bv = n.beta.iter().map(|&i| p[i as usize]).collect();
        }
    }

    /// The network's output for `batch` and, given d loss / d output (`dout_of(output)`),
    /// every parameter's gradient (flat layout, summed over the batch). The batch is split
    /// over the cores; `dout_of` sees the whole output.
    pub fn forward_backward(&self, batch: &Batch, dout_of: impl Fn(&[f32]) -> Vec<f32>) -> (Vec<f32>, Vec<f32>) {
        let b = batch.t.len();
        let f = self.transition_dim;
        let hf = batch.h * f;
        let parts = PARTS.clamp(1, b.max(1));
        let per = b.div_ceil(parts).max(1);
        let ranges: Vec<(usize, usize)> = (0..b.div_ceil(per)).map(|i| (i * per, ((i + 1) * per).min(b))).collect();
        let d_in = if batch.n_tokens > 0 && b > 0 { batch.tokens.len() / (b * batch.n_tokens) } else { 0 };
        let g = self.global_dim;
        let sub = |s0: usize, s1: usize| Batch {
            t: &batch.t[s0..s1],
            x: &batch.x[s0 * hf..s1 * hf],
            h: batch.h,
            tokens: if d_in > 0 { &batch.tokens[s0 * batch.n_tokens * d_in..s1 * batch.n_tokens * d_in] } else { &[] },
            n_tokens: batch.n_tokens,
            lengths: batch.lengths.map(|l| &l[s0..s1]),
            global: if g > 0 { &batch.global[s0 * g..s1 * g] } else { &[] },
        };
        let forwards: Vec<(Vec<f32>, Tape)> = ranges.par_iter().map(|&(s0, s1)| self.forward(&sub(s0, s1))).collect();
        let out: Vec<f32> = forwards.iter().flat_map(|(o, _)| o.iter().copied()).collect();
        let dout = dout_of(&out);
        assert_eq!(dout.len(), out.len(), "fused training: gradient of the output has the wrong size");
        let grads = forwards
            .into_par_iter()
            .zip(ranges.par_iter())
            .map(|((_, tape), &(s0, s1))| self.backward(&sub(s0, s1), tape, &dout[s0 * hf..s1 * hf]))
            .collect::<Vec<_>>()
            .into_iter()
            // Summed in part order, on one thread: the same floats however the parts ran.
            .reduce(|mut a, b| {
                a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                a
            })
            .unwrap_or_else(|| vec![0.0; self.fmap.len()]);
        (out, self.scatter(&grads))
    }

    /// The conditioning's forward pass: sinusoidal time embedding through its MLP, the history
    /// LSTM's last state, the global vector; concatenated and activated once for every block.
    fn embed(&self, batch: &Batch) -> CondTape {
        let b = batch.t.len();
        let half = self.freqs.len();
        let mut te0 = Vec::with_capacity(b * 2 * half);
        for &ti in batch.t {
            let args: Vec<f32> = self.freqs.iter().map(|f| ti * self.time_scale * f).collect();
            te0.extend(args.iter().map(|a| a.sin()));
            te0.extend(args.iter().map(|a| a.cos()));
        }
        let a1 = self.time1.forward(&te0, b);
        let m1 = mish_fwd(&a1);
        let te = self.time2.forward(&m1, b);
        let lstm = self.lstm.as_ref().filter(|_| batch.n_tokens > 0).map(|l| l.forward(batch.tokens, b, batch.n_tokens, batch.lengths));
        let hd = lstm.as_ref().map_or(0, |(h, _)| h.len() / b.max(1));
        let g = if batch.global.is_empty() { 0 } else { self.global_dim };
        let e = hd + g;
        let tdim = self.time2.n;
        let mut cond = Vec::with_capacity(b * (e + tdim));
        for s in 0..b {
            if let Some((h, _)) = &lstm {
                cond.extend_from_slice(&h[s * hd..(s + 1) * hd]);
            }
            cond.extend_from_slice(&batch.global[s * g..(s + 1) * g]);
            cond.extend_from_slice(&te[s * tdim..(s + 1) * tdim]);
        }
        let cond_act = mish_fwd(&cond);
        CondTape { te0, a1, m1, cond, cond_act, lstm: lstm.map(|(_, c)| c), hd, e }
    }

    fn forward(&self, batch: &Batch) -> (Vec<f32>, Tape) {
        let b = batch.t.len();
        let ct = self.embed(batch);
        let cond_act = &ct.cond_act;
        let (mut h, mut l, mut c) = (batch.x.to_vec(), batch.h, self.transition_dim);
        let mut down_tapes = Vec::new();
        let mut skips = Vec::new();
        for (i, (r1, r2, down)) in self.downs.iter().enumerate() {
            let (h1, rc1) = r1.forward(h, b, l, c, &cond_act);
            let c_in = c;
            c = r1.c_out();
            let (h2, rc2) = r2.forward(h1, b, l, c, &cond_act);
            if i > 0 {
                skips.push((h2.clone(), c));
            }
            let (next, du, l_in) = match down {
                Some(d) => {
                    let (rows, l_out) = unfold(&h2, b, l, c, 3, 2);
                    let y = d.forward(&rows, b * l_out);
                    let l_in = l;
                    l = l_out;
                    (y, Some(rows), l_in)
                }
                None => (h2, None, l),
            };
            down_tapes.push((rc1, rc2, du, c_in, l_in));
            h = next;
        }
        let mut mid_tapes = Vec::new();
        for r in &self.mid {
            let (y, rc) = r.forward(h, b, l, c, &cond_act);
            mid_tapes.push(rc);
            h = y;
        }
        let mut up_tapes = Vec::new();
        for (r1, r2, up) in &self.ups {
            let (skip, cs) = skips.pop().expect("one skip per up stage");
            let mut cat = Vec::with_capacity(b * l * (c + cs));
            for (row, srow) in h.chunks_exact(c).zip(skip.chunks_exact(cs)) {
                cat.extend_from_slice(row);
                cat.extend_from_slice(srow);
            }
            let (c_main, c_cat) = (c, c + cs);
            let (h1, rc1) = r1.forward(cat, b, l, c_cat, &cond_act);
            c = r1.c_out();
            let (h2, rc2) = r2.forward(h1, b, l, c, &cond_act);
            let (rows, _) = unfold(&h2, b, l, c, 3, 1);
            h = up.forward(&rows, b * l);
            up_tapes.push((rc1, rc2, rows, c_main, cs, l));
            l *= 2;
        }
        let (hf, fb) = self.final_block.forward(&h, b, l, c, None);
        let out = self.final_conv.forward(&hf, b * l);
        (out, Tape { cond: ct, down_tapes, mid_tapes, up_tapes, final_in: (fb, hf, c, l) })
    }

    /// The gradients in the fused layout ([`Self::scatter`] maps them to the flat parameters).
    fn backward(&self, batch: &Batch, tape: Tape, dout: &[f32]) -> Vec<f32> {
        let b = batch.t.len();
        let mut grads = vec![0f32; self.fmap.len()];
        let mut dcond = vec![0f32; tape.cond.cond_act.len()];
        let (fb, hf, mut c, mut l) = tape.final_in;
        let dhf = self.final_conv.backward(&hf, dout, b * l, &mut grads, true);
        let mut dh = self.final_block.backward(&fb, &dhf, b, l, c, &mut grads);
        // Up stages in reverse; each returns the gradient of its skip input.
        let mut dskips = Vec::new();
        for ((r1, r2, up), (rc1, rc2, rows, c_main, cs, l_in)) in self.ups.iter().zip(tape.up_tapes).rev() {
            l = l_in;
            let du = up.backward(&rows, &dh, b * l, &mut grads, true);
            let dh2 = fold(&du, b, l, c, 3, 1);
            let dh1 = r2.backward(&rc2, &dh2, b, l, c, &tape.cond.cond_act, &mut dcond, &mut grads);
            let dcat = r1.backward(&rc1, &dh1, b, l, c_main + cs, &tape.cond.cond_act, &mut dcond, &mut grads);
            let mut dmain = Vec::with_capacity(b * l * c_main);
            let mut dskip = Vec::with_capacity(b * l * cs);
            for row in dcat.chunks_exact(c_main + cs) {
                dmain.extend_from_slice(&row[..c_main]);
                dskip.extend_from_slice(&row[c_main..]);
            }
            dskips.push(dskip);
            dh = dmain;
            c = c_main;
        }
        for (r, rc) in self.mid.iter().zip(tape.mid_tapes).rev() {
            dh = r.backward(&rc, &dh, b, l, c, &tape.cond.cond_act, &mut dcond, &mut grads);
        }
        // Skips were pushed at down stages 1.. and popped by the up stages, the first up taking the
        // last skip; the ups ran backwards above, so dskips ends with the last-pushed skip.
        for (i, ((r1, r2, down), (rc1, rc2, du_rows, c_in, l_in))) in self.downs.iter().zip(tape.down_tapes).enumerate().rev() {
            let c_out = r1.c_out();
            if let (Some(d), Some(rows)) = (down, du_rows) {
                let l_out = l;
                let dr = d.backward(&rows, &dh, b * l_out, &mut grads, true);
                l = l_in;
                dh = fold(&dr, b, l, c_out, 3, 2);
            }
            if i > 0 {
                let ds = dskips.pop().expect("one skip gradient per skipping stage");
                dh.iter_mut().zip(&ds).for_each(|(a, v)| *a += v);
            }
            let dh1 = r2.backward(&rc2, &dh, b, l, c_out, &tape.cond.cond_act, &mut dcond, &mut grads);
            dh = r1.backward(&rc1, &dh1, b, l, c_in, &tape.cond.cond_act, &mut dcond, &mut grads);
        }
        // cond_act = Mish([enc | te]).
        let dc = mish_bwd(&tape.cond.cond, &dcond);
        let width = tape.cond.e + self.time2.n;
        let mut dte = Vec::with_capacity(b * self.time2.n);
        let mut denc = Vec::with_capacity(b * tape.cond.hd);
        for row in dc.chunks_exact(width) {
            denc.extend_from_slice(&row[..tape.cond.hd]);
            dte.extend_from_slice(&row[tape.cond.e..]);
        }
        let dm1 = self.time2.backward(&tape.cond.m1, &dte, b, &mut grads, true);
        let da1 = mish_bwd(&tape.cond.a1, &dm1);
        self.time1.backward(&tape.cond.te0, &da1, b, &mut grads, false);
        if let (Some(lstm), Some(lc)) = (&self.lstm, &tape.cond.lstm) {
            lstm.backward(lc, &denc, b, &mut grads);
        }
        grads
    }
}

type DownTape = (ResCache, ResCache, Option<Vec<f32>>, usize, usize);
type UpTape = (ResCache, ResCache, Vec<f32>, usize, usize, usize);

/// What the backward pass needs of one forward pass.
/// What [`FusedUnet::embed`] leaves for the backward pass (the [`Tape`]'s first part).
struct CondTape {
    te0: Vec<f32>,
    a1: Vec<f32>,
    m1: Vec<f32>,
    cond: Vec<f32>,
    cond_act: Vec<f32>,
    lstm: Option<LstmCache>,
    hd: usize,
    e: usize,
}

struct Tape {
    cond: CondTape,
    down_tapes: Vec<DownTape>,
    mid_tapes: Vec<ResCache>,
    up_tapes: Vec<UpTape>,
    final_in: (BlockCache, Vec<f32>, usize, usize),
}

/// Adam as burn's `AdamConfig` (β₁ 0.9, β₂ 0.999, bias-corrected moments, ε added to √v̂),
/// over the flat parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct Adam {
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub step: u64,
    pub m: Vec<f32>,
    pub v: Vec<f32>,
}

impl Adam {
    pub fn new(n: usize, eps: f32) -> Self {
        Self { beta1: 0.9, beta2: 0.999, eps, step: 0, m: vec![0.0; n], v: vec![0.0; n] }
    }
    /// The state as bytes: "ADAM1", step, length, β₁, β₂, ε, then m and v (little-endian).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(29 + 8 * self.m.len());
        out.extend_from_slice(b"ADAM1");
        out.extend_from_slice(&self.step.to_le_bytes());
        out.extend_from_slice(&(self.m.len() as u64).to_le_bytes());
        for v in [self.beta1, self.beta2, self.eps] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        for v in self.m.iter().chain(&self.v) {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out
    }
    pub fn from_bytes(b: &[u8]) -> Option<Self> {
        let u64_at = |o: usize| b.get(o..o + 8).map(|s| u64::from_le_bytes(s.try_into().unwrap()));
        let f32_at = |o: usize| b.get(o..o + 4).map(|s| f32::from_le_bytes(s.try_into().unwrap()));
        if b.get(..5)? != b"ADAM1" {
            return None;
        }
        let (step, n) = (u64_at(5)?, u64_at(13)? as usize);
        if b.len() != 33 + 8 * n {
            return None;
        }
        let vals: Vec<f32> = (0..2 * n).map(|i| f32_at(33 + 4 * i).unwrap_or(0.0)).collect();
        Some(Self { beta1: f32_at(21)?, beta2: f32_at(25)?, eps: f32_at(29)?, step, m: vals[..n].to_vec(), v: vals[n..].to_vec() })
    }
    pub fn update(&mut self, params: &mut [f32], grads: &[f32], lr: f32) {
        self.step += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let c1 = 1.0 - b1.powi(self.step as i32);
        let c2 = 1.0 - b2.powi(self.step as i32);
        let eps = self.eps;
        params
            .par_chunks_mut(16_384)
            .zip(grads.par_chunks(16_384))
            .zip(self.m.par_chunks_mut(16_384))
            .zip(self.v.par_chunks_mut(16_384))
            .for_each(|(((p, g), m), v)| {
                for i in 0..p.len() {
                    m[i] = b1 * m[i] + (1.0 - b1) * g[i];
                    v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
                    let mh = m[i] / c1;
                    let vh = v[i] / c2;
                    p[i] -= lr * mh / (vh.sqrt() + eps);
                }
            });
    }
}

#[cfg(test)]
mod tests {
    use super::super::UnetConfig;
    use super::*;
    use crate::engine::models::noise::{randn, tensor3};
    use burn::optim::GradientsParams;
    use rand::SeedableRng;

    /// burn's gradients in `gp`, one vector per parameter of `net` in visit order (zeros where
    /// a parameter got none).
    fn burn_grads(gp: &GradientsParams, net: &ConditionalUnet1d) -> Vec<Vec<f32>> {
        struct Grads<'a>(&'a GradientsParams, Vec<Vec<f32>>);
        impl ModuleVisitor for Grads<'_> {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                let n = param.val().shape().num_elements();
                self.1.push(self.0.get::<D>(param.id).map(values).unwrap_or_else(|| vec![0.0; n]));
            }
        }
        let mut g = Grads(gp, Vec::new());
        net.visit(&mut g);
        g.1
    }

    /// burn's gradient of sum(out · w) for a random w against the fused backward, every
    /// parameter, relative to the largest gradient of that parameter tensor.
    fn compare(cfg: UnetConfig, b: usize, h: usize, lengths: Option<Vec<usize>>, seed: u64) {
        let device = Device::flex();
        let ad = device.clone().autodiff();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let net = ConditionalUnet1d::new_seeded(&cfg, &ad, 5);
        let f = cfg.transition_dim;
        let inp = super::super::TestInputs::random(&cfg, b, h, lengths, &mut rng);
        let wout = randn(&mut rng, b * h * f);
        let out = net.forward(
            Tensor::<1>::from_floats(inp.t.as_slice(), &ad),
            tensor3(inp.x.clone(), [b, h, f], &ad),
            net.encode(&inp.cond(&cfg, &ad)),
        );
        let loss = (out.clone() * tensor3(wout.clone(), [b, h, f], &ad)).sum();
        let want_out = values(out);
        let want_grads = burn_grads(&GradientsParams::from_grads(loss.backward(), &net), &net);

        let flat = FlatParams::of(&net.valid());
        let mut fused = FusedUnet::new(&net.valid(), &flat);
        fused.load(&flat.values);
        let batch = Batch {
            t: &inp.t,
            x: &inp.x,
            h,
            tokens: &inp.tokens,
            n_tokens: inp.n_tokens,
            lengths: inp.lengths.as_deref(),
            global: &inp.global,
        };
        let (got_out, grads) = fused.forward_backward(&batch, |_| wout.clone());
        let (worst, scale) = super::super::worst_and_scale(&want_out, &got_out);
        assert!(worst <= 1e-4 * scale.max(1.0), "{cfg:?}: fused forward differs by {worst}");

        // The conv biases before a GroupNorm have a gradient of exactly zero in theory (the norm
        // removes the mean), so both sides are rounding noise: a floor relative to the largest
        // gradient of the network keeps the check relative where there is a signal.
        let global = want_grads.iter().flatten().map(|v| v.abs()).fold(0f32, f32::max);
        let mut off = 0;
        let mut checked = 0;
        for (i, want) in want_grads.iter().enumerate() {
            let n = want.len();
            let (worst, scale) = super::super::worst_and_scale(want, &grads[off..off + n]);
            assert!(
                worst <= 1e-4 * scale.max(1e-2 * global),
                "{cfg:?}: parameter #{i} ({n} values): fused gradient differs by {worst} (largest {scale}; of the network {global})"
            );
            off += n;
            checked += (scale > 0.0) as usize;
        }
        assert_eq!(off, grads.len());
        assert!(checked * 10 >= want_grads.len() * 9, "most parameters have a nonzero gradient ({checked} of {})", want_grads.len());
    }

    #[test]
    fn fused_gradients_equal_burns_autodiff_for_every_domains_shape() {
        for (i, (_, cfg, b, h, lengths)) in super::super::domain_shapes().into_iter().enumerate() {
            compare(cfg, b, h, lengths, 31 + i as u64);
        }
    }

    #[test]
    fn fused_gradients_equal_burns_at_the_paper_size() {
        compare(UnetConfig::default(), 2, 60, None, 34);
    }

    #[test]
    fn adam_matches_burns_and_its_state_round_trips() {
        use burn::optim::{AdamConfig, GradientsParams};
        let device = Device::flex();
        let ad = device.clone().autodiff();
        let cfg = UnetConfig { dim: 8, transition_dim: 2, history_dim: 0, ..UnetConfig::default() };
        let mut net = ConditionalUnet1d::new_seeded(&cfg, &ad, 4);
        let mut optim = AdamConfig::new().with_epsilon(1e-8).init();
        let mut params = FlatParams::of(&net.valid()).values;
        let mut adam = Adam::new(params.len(), 1e-8);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        for step in 0..3 {
            // The same gradient on both sides: burn's of sum(out · w), read back in visit order.
            let w = randn(&mut rng, 2 * 16 * 2);
            let x = randn(&mut rng, 2 * 16 * 2);
            let out = net.forward(Tensor::<1>::from_floats([0.1, 0.7], &ad), tensor3(x, [2, 16, 2], &ad), None);
            let gp = GradientsParams::from_grads((out * tensor3(w, [2, 16, 2], &ad)).sum().backward(), &net);
            let flat_grads: Vec<f32> = burn_grads(&gp, &net).concat();
            net = optim.step(1e-3, net, gp);
            adam.update(&mut params, &flat_grads, 1e-3);
            let want = FlatParams::of(&net.valid()).values;
            let (worst, _) = super::super::worst_and_scale(&want, &params);
            assert!(worst < 1e-6, "step {step}: fused Adam differs from burn's by {worst}");
        }
        assert_eq!(Adam::from_bytes(&adam.to_bytes()), Some(adam.clone()));
        assert_eq!(Adam::from_bytes(&adam.to_bytes()[..40]), None, "a truncated state is refused");
    }

    #[test]
    fn flat_parameters_round_trip_into_the_module() {
        let device = Device::flex();
        let cfg = UnetConfig { dim: 8, transition_dim: 2, global_dim: 3, ..UnetConfig::default() };
        let net = ConditionalUnet1d::new_seeded(&cfg, &device, 3);
        let flat = FlatParams::of(&net);
        assert_eq!(flat.values.len(), net.num_params());
        let doubled: Vec<f32> = flat.values.iter().map(|v| v * 2.0).collect();
        let net2 = FlatParams::write_into(&doubled, net.clone());
        assert_eq!(FlatParams::of(&net2).values, doubled);
    }
}
