//! Fused CPU kernels with hand-written backward passes, plus the plain
//! candle compositions they replace.
//!
//! Why: on CPU a small transformer step is dominated not by matmuls but by
//! elementwise passes and their autograd bookkeeping. Each candle op costs an
//! allocation and a pass in the forward, and in the backward a gradient that
//! is accumulated as `zeros_like + grad` (two more passes). candle's GELU
//! backward alone is a dozen passes over the MLP hidden tensor, a LayerNorm
//! written from primitives is ~7 forward and ~15 backward nodes. Every kernel
//! here is one forward node whose backward is one more kernel launched
//! without graph recording (`apply_op*_no_bwd`), so the graph holds one node
//! where candle would hold ten.
//!
//! candle's own fused CPU ops (`candle_nn::ops::layer_norm`, the fused
//! `LayerNorm` path, `softmax_last_dim`, `rms_norm`, `rope`) record no
//! backward and silently cut gradients, which is why they are not used.
//!
//! Every kernel has a `Composite` twin built from differentiable candle
//! primitives. It is what runs on non-CPU devices (the custom ops only have a
//! CPU implementation), what the benchmark calls the naive baseline, and what
//! the tests compare the fused forward *and* backward against.
//!
//! Determinism: reductions inside a kernel are split into fixed-size chunks
//! and combined in chunk order, so results do not depend on the rayon thread
//! count.
//!
//! Layout convention: token tensors are token-major 2-D `[T * B, d]` with row
//! `r = t * B + b`; per-sample modulation vectors are `[B, d]` (rows may be
//! strided, e.g. column slices of a `[B, 6d]` tensor).

use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor, D,
};
use rayon::prelude::*;

/// Which implementation of the elementwise building blocks a model uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernels {
    /// Fused CPU custom ops (default on CPU).
    Fused,
    /// Differentiable candle primitives, heads batched (default off-CPU).
    Composite,
    /// Candle primitives and a per-head attention loop: the benchmark baseline.
    Naive,
}

impl Kernels {
    pub fn for_device(dev: &candle_core::Device) -> Self {
        if dev.is_cpu() {
            Kernels::Fused
        } else {
            Kernels::Composite
        }
    }
}

/// Rows per task in parallel loops; fixed so that results are independent of
/// the number of threads.
const ROWS_PER_TASK: usize = 64;

fn cslice<'a>(s: &'a CpuStorage, l: &Layout, what: &'static str) -> Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => bail!("{what}: expected a contiguous f32 tensor"),
    }
}

/// A `[B, d]` view with unit column stride: (data, offset, row stride).
fn rows2d<'a>(
    s: &'a CpuStorage,
    l: &Layout,
    what: &'static str,
) -> Result<(&'a [f32], usize, usize, usize, usize)> {
    let data = s.as_slice::<f32>()?;
    let dims = l.dims();
    let st = l.stride();
    if dims.len() != 2 || (dims[1] > 1 && st[1] != 1) {
        bail!("{what}: expected a [B, d] tensor with unit column stride, got {dims:?} {st:?}");
    }
    Ok((data, l.start_offset(), st[0], dims[0], dims[1]))
}

#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

#[inline]
fn row_stats(x: &[f32], eps: f32) -> (f32, f32) {
    let n = x.len() as f32;
    let mut s = 0f32;
    for &v in x {
        s += v;
    }
    let mean = s / n;
    let mut q = 0f32;
    for &v in x {
        let c = v - mean;
        q += c * c;
    }
    (mean, 1.0 / (q / n + eps).sqrt())
}

fn last_dim(l: &Layout) -> usize {
    *l.dims().last().unwrap_or(&1)
}

// ---------------------------------------------------------------- LayerNorm

struct LayerNormOp {
    eps: f32,
}

impl CustomOp1 for LayerNormOp {
    fn name(&self) -> &'static str {
        "fact-layer-norm"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cslice(s, l, "layer_norm")?;
        let d = last_dim(l);
        let mut y = vec![0f32; x.len()];
        let eps = self.eps;
        y.par_chunks_mut(d * ROWS_PER_TASK)
            .zip(x.par_chunks(d * ROWS_PER_TASK))
            .for_each(|(yc, xc)| {
                for (yr, xr) in yc.chunks_exact_mut(d).zip(xc.chunks_exact(d)) {
                    let (mean, rstd) = row_stats(xr, eps);
                    for (o, &v) in yr.iter_mut().zip(xr) {
                        *o = (v - mean) * rstd;
                    }
                }
            });
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }
    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let g = grad.contiguous()?;
        Ok(Some(
            arg.apply_op2_no_bwd(&g, &LayerNormBwd { eps: self.eps })?,
        ))
    }
}

struct LayerNormBwd {
    eps: f32,
}

/// dx = rstd * (g - mean(g) - xhat * mean(g * xhat)) for one row.
#[inline]
fn ln_row_bwd(xr: &[f32], gr: &[f32], out: &mut [f32], eps: f32) {
    let (mean, rstd) = row_stats(xr, eps);
    let n = xr.len() as f32;
    let mut gs = 0f32;
    let mut gx = 0f32;
    for (&x, &g) in xr.iter().zip(gr) {
        gs += g;
        gx += g * (x - mean) * rstd;
    }
    let gm = gs / n;
    let gxm = gx / n;
    for ((o, &x), &g) in out.iter_mut().zip(xr).zip(gr) {
        *o = rstd * (g - gm - (x - mean) * rstd * gxm);
    }
}

impl CustomOp2 for LayerNormBwd {
    fn name(&self) -> &'static str {
        "fact-layer-norm-bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = cslice(s1, l1, "layer_norm_bwd x")?;
        let g = cslice(s2, l2, "layer_norm_bwd g")?;
        let d = last_dim(l1);
        let mut dx = vec![0f32; x.len()];
        let eps = self.eps;
        dx.par_chunks_mut(d * ROWS_PER_TASK)
            .zip(x.par_chunks(d * ROWS_PER_TASK))
            .zip(g.par_chunks(d * ROWS_PER_TASK))
            .for_each(|((oc, xc), gc)| {
                for ((o, xr), gr) in oc
                    .chunks_exact_mut(d)
                    .zip(xc.chunks_exact(d))
                    .zip(gc.chunks_exact(d))
                {
                    ln_row_bwd(xr, gr, o, eps);
                }
            });
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

fn layer_norm_composite(x: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
    xc.broadcast_div(&(var + eps)?.sqrt()?)
}

/// LayerNorm over the last dim without affine parameters.
pub fn layer_norm(x: &Tensor, eps: f64, k: Kernels) -> Result<Tensor> {
    match k {
        Kernels::Fused => x.contiguous()?.apply_op1(LayerNormOp { eps: eps as f32 }),
        _ => layer_norm_composite(x, eps),
    }
}

// --------------------------------------------------- LayerNorm + modulation

/// y = LN(x) * (1 + scale[b]) + shift[b], x: [T*B, d], shift/scale: [B, d].
struct LnModulateOp {
    eps: f32,
}

impl CustomOp3 for LnModulateOp {
    fn name(&self) -> &'static str {
        "fact-ln-modulate"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = cslice(s1, l1, "ln_modulate x")?;
        let (sh, sh_off, sh_st, bsz, d) = rows2d(s2, l2, "ln_modulate shift")?;
        let (sc, sc_off, sc_st, _, _) = rows2d(s3, l3, "ln_modulate scale")?;
        let eps = self.eps;
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(d * ROWS_PER_TASK)
            .zip(x.par_chunks(d * ROWS_PER_TASK))
            .enumerate()
            .for_each(|(ci, (yc, xc))| {
                for (ri, (yr, xr)) in yc.chunks_exact_mut(d).zip(xc.chunks_exact(d)).enumerate() {
                    let b = (ci * ROWS_PER_TASK + ri) % bsz;
                    let shr = &sh[sh_off + b * sh_st..sh_off + b * sh_st + d];
                    let scr = &sc[sc_off + b * sc_st..sc_off + b * sc_st + d];
                    let (mean, rstd) = row_stats(xr, eps);
                    for (((o, &v), &s0), &s1) in yr.iter_mut().zip(xr).zip(shr).zip(scr) {
                        *o = (v - mean) * rstd * (1.0 + s1) + s0;
                    }
                }
            });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }
    fn bwd(
        &self,
        x: &Tensor,
        shift: &Tensor,
        scale: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = grad.contiguous()?;
        let (bsz, d) = shift.dims2()?;
        let n = x.elem_count();
        let flat = x.apply_op3_no_bwd(scale, &g, &LnModulateBwd { eps: self.eps })?;
        let dx = flat.narrow(0, 0, n)?.reshape(x.shape())?;
        let dshift = flat.narrow(0, n, bsz * d)?.reshape((bsz, d))?;
        let dscale = flat.narrow(0, n + bsz * d, bsz * d)?.reshape((bsz, d))?;
        Ok((Some(dx), Some(dshift), Some(dscale)))
    }
}

/// Output: flat [dx (T*B*d) | dshift (B*d) | dscale (B*d)].
struct LnModulateBwd {
    eps: f32,
}

impl CustomOp3 for LnModulateBwd {
    fn name(&self) -> &'static str {
        "fact-ln-modulate-bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = cslice(s1, l1, "ln_modulate_bwd x")?;
        let (sc, sc_off, sc_st, bsz, d) = rows2d(s2, l2, "ln_modulate_bwd scale")?;
        let g = cslice(s3, l3, "ln_modulate_bwd g")?;
        let n = x.len();
        let t_len = n / (bsz * d);
        let eps = self.eps;
        let mut out = vec![0f32; n + 2 * bsz * d];
        let (dx, rest) = out.split_at_mut(n);
        let (dsh, dsc) = rest.split_at_mut(bsz * d);
        let dx_ptr = SendPtr(dx.as_mut_ptr());
        // One task per sample b: it owns rows t*B+b of dx and row b of dshift/dscale.
        dsh.par_chunks_mut(d)
            .zip(dsc.par_chunks_mut(d))
            .enumerate()
            .for_each(|(b, (dshr, dscr))| {
                let p = dx_ptr;
                let scr = &sc[sc_off + b * sc_st..sc_off + b * sc_st + d];
                let mut gh = vec![0f32; d];
                for t in 0..t_len {
                    let r = t * bsz + b;
                    let xr = &x[r * d..(r + 1) * d];
                    let gr = &g[r * d..(r + 1) * d];
                    let (mean, rstd) = row_stats(xr, eps);
                    for i in 0..d {
                        let xh = (xr[i] - mean) * rstd;
                        dshr[i] += gr[i];
                        dscr[i] += gr[i] * xh;
                        gh[i] = gr[i] * (1.0 + scr[i]);
                    }
                    // SAFETY: row r = t*B + b is written only by the task of sample b.
                    let o = unsafe { std::slice::from_raw_parts_mut(p.0.add(r * d), d) };
                    ln_row_bwd(xr, &gh, o, eps);
                }
            });
        let len = out.len();
        Ok((CpuStorage::F32(out), Shape::from(len)))
    }
}

fn rows_as_tbd(x: &Tensor, bsz: usize) -> Result<Tensor> {
    let (n, d) = x.dims2()?;
    x.reshape((n / bsz, bsz, d))
}

/// LN(x) * (1 + scale) + shift with per-sample shift/scale ([B, d]).
pub fn ln_modulate(
    x: &Tensor,
    shift: &Tensor,
    scale: &Tensor,
    eps: f64,
    k: Kernels,
) -> Result<Tensor> {
    match k {
        Kernels::Fused => x
            .contiguous()?
            .apply_op3(shift, scale, LnModulateOp { eps: eps as f32 }),
        _ => {
            let (bsz, _) = shift.dims2()?;
            let xn = layer_norm_composite(&rows_as_tbd(x, bsz)?, eps)?;
            let y = xn
                .broadcast_mul(&(scale + 1.0)?.unsqueeze(0)?)?
                .broadcast_add(&shift.unsqueeze(0)?)?;
            y.reshape(x.shape())
        }
    }
}

// ------------------------------------------------------------ gated residual

/// out = x + gate[b] * y, x/y: [T*B, d], gate: [B, d].
struct GatedResidualOp;

impl CustomOp3 for GatedResidualOp {
    fn name(&self) -> &'static str {
        "fact-gated-residual"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = cslice(s1, l1, "gated_residual x")?;
        let y = cslice(s2, l2, "gated_residual y")?;
        let (gt, g_off, g_st, bsz, d) = rows2d(s3, l3, "gated_residual gate")?;
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(d * ROWS_PER_TASK)
            .zip(x.par_chunks(d * ROWS_PER_TASK))
            .zip(y.par_chunks(d * ROWS_PER_TASK))
            .enumerate()
            .for_each(|(ci, ((oc, xc), yc))| {
                for (ri, ((o, xr), yr)) in oc
                    .chunks_exact_mut(d)
                    .zip(xc.chunks_exact(d))
                    .zip(yc.chunks_exact(d))
                    .enumerate()
                {
                    let b = (ci * ROWS_PER_TASK + ri) % bsz;
                    let gr = &gt[g_off + b * g_st..g_off + b * g_st + d];
                    for (((o, &xv), &yv), &gv) in o.iter_mut().zip(xr).zip(yr).zip(gr) {
                        *o = xv + gv * yv;
                    }
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
    fn bwd(
        &self,
        _x: &Tensor,
        y: &Tensor,
        gate: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = grad.contiguous()?;
        let (bsz, d) = gate.dims2()?;
        let n = y.elem_count();
        let flat = y.apply_op3_no_bwd(gate, &g, &GatedResidualBwd)?;
        let dy = flat.narrow(0, 0, n)?.reshape(y.shape())?;
        let dgate = flat.narrow(0, n, bsz * d)?.reshape((bsz, d))?;
        Ok((Some(g), Some(dy), Some(dgate)))
    }
}

/// Output: flat [dy (T*B*d) | dgate (B*d)].
struct GatedResidualBwd;

impl CustomOp3 for GatedResidualBwd {
    fn name(&self) -> &'static str {
        "fact-gated-residual-bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let y = cslice(s1, l1, "gated_residual_bwd y")?;
        let (gt, g_off, g_st, bsz, d) = rows2d(s2, l2, "gated_residual_bwd gate")?;
        let g = cslice(s3, l3, "gated_residual_bwd g")?;
        let n = y.len();
        let t_len = n / (bsz * d);
        let mut out = vec![0f32; n + bsz * d];
        let (dy, dgate) = out.split_at_mut(n);
        let dy_ptr = SendPtr(dy.as_mut_ptr());
        dgate.par_chunks_mut(d).enumerate().for_each(|(b, dgr)| {
            let p = dy_ptr;
            let gr_b = &gt[g_off + b * g_st..g_off + b * g_st + d];
            for t in 0..t_len {
                let r = t * bsz + b;
                let yr = &y[r * d..(r + 1) * d];
                let gr = &g[r * d..(r + 1) * d];
                // SAFETY: row r = t*B + b is written only by the task of sample b.
                let o = unsafe { std::slice::from_raw_parts_mut(p.0.add(r * d), d) };
                for i in 0..d {
                    o[i] = gr[i] * gr_b[i];
                    dgr[i] += gr[i] * yr[i];
                }
            }
        });
        let len = out.len();
        Ok((CpuStorage::F32(out), Shape::from(len)))
    }
}

/// x + gate * y with a per-sample gate ([B, d]).
pub fn gated_residual(x: &Tensor, y: &Tensor, gate: &Tensor, k: Kernels) -> Result<Tensor> {
    match k {
        Kernels::Fused => x
            .contiguous()?
            .apply_op3(&y.contiguous()?, gate, GatedResidualOp),
        _ => {
            let (bsz, _) = gate.dims2()?;
            let gy = rows_as_tbd(y, bsz)?.broadcast_mul(&gate.unsqueeze(0)?)?;
            x + gy.reshape(x.shape())?
        }
    }
}

// ------------------------------------------------------------------ softmax

/// softmax(scale * x) over the last dim.
struct SoftmaxOp {
    scale: f32,
}

impl CustomOp1 for SoftmaxOp {
    fn name(&self) -> &'static str {
        "fact-softmax"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cslice(s, l, "softmax")?;
        let d = last_dim(l);
        let scale = self.scale;
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(d * ROWS_PER_TASK)
            .zip(x.par_chunks(d * ROWS_PER_TASK))
            .for_each(|(yc, xc)| {
                for (yr, xr) in yc.chunks_exact_mut(d).zip(xc.chunks_exact(d)) {
                    let mut m = f32::NEG_INFINITY;
                    for &v in xr {
                        m = m.max(v);
                    }
                    let mut s = 0f32;
                    for (o, &v) in yr.iter_mut().zip(xr) {
                        let e = fast_exp((v - m) * scale);
                        *o = e;
                        s += e;
                    }
                    let inv = 1.0 / s;
                    for o in yr.iter_mut() {
                        *o *= inv;
                    }
                }
            });
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }
    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let g = grad.contiguous()?;
        Ok(Some(
            res.apply_op2_no_bwd(&g, &SoftmaxBwd { scale: self.scale })?,
        ))
    }
}

struct SoftmaxBwd {
    scale: f32,
}

impl CustomOp2 for SoftmaxBwd {
    fn name(&self) -> &'static str {
        "fact-softmax-bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let y = cslice(s1, l1, "softmax_bwd y")?;
        let g = cslice(s2, l2, "softmax_bwd g")?;
        let d = last_dim(l1);
        let scale = self.scale;
        let mut dx = vec![0f32; y.len()];
        dx.par_chunks_mut(d * ROWS_PER_TASK)
            .zip(y.par_chunks(d * ROWS_PER_TASK))
            .zip(g.par_chunks(d * ROWS_PER_TASK))
            .for_each(|((oc, yc), gc)| {
                for ((o, yr), gr) in oc
                    .chunks_exact_mut(d)
                    .zip(yc.chunks_exact(d))
                    .zip(gc.chunks_exact(d))
                {
                    let mut dot = 0f32;
                    for (&yv, &gv) in yr.iter().zip(gr) {
                        dot += yv * gv;
                    }
                    for ((o, &yv), &gv) in o.iter_mut().zip(yr).zip(gr) {
                        *o = scale * yv * (gv - dot);
                    }
                }
            });
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

/// softmax(scale * x) over the last dim.
pub fn softmax_scaled(x: &Tensor, scale: f64, k: Kernels) -> Result<Tensor> {
    match k {
        Kernels::Fused => x.contiguous()?.apply_op1(SoftmaxOp {
            scale: scale as f32,
        }),
        _ => candle_nn::ops::softmax(&(x * scale)?, D::Minus1),
    }
}

// ------------------------------------------------------------ bias + GELU

const GELU_K0: f32 = 0.797_884_6; // sqrt(2 / pi)
const GELU_K1: f32 = 0.044_715;

/// exp(x) to a few ulp without libm: Cody-Waite reduction x = n ln2 + r,
/// |r| <= ln2 / 2, and a degree-7 Taylor polynomial of e^r (truncation error
/// < 1e-8). Branch-free so that loops over it vectorise; libm's `tanhf` and
/// `expf` are scalar calls and were the largest non-matmul cost of a step.
#[inline(always)]
pub(crate) fn fast_exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4; // exactly representable, few mantissa bits
    const LN2_LO: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    let xc = x.clamp(-87.0, 88.0);
    let n = (xc * LOG2E + ROUND) - ROUND;
    let r = (xc - n * LN2_HI) - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0
                        + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    let scale = f32::from_bits((((n as i32) + 127) as u32) << 23);
    if x < -87.0 {
        0.0
    } else {
        p * scale
    }
}

/// sigmoid(2u) = 0.5 * (1 + tanh(u)): the tanh-GELU written with one exp.
#[inline(always)]
fn gelu_gate(x: f32) -> (f32, f32) {
    let u2 = 2.0 * GELU_K0 * (x + GELU_K1 * x * x * x);
    let s = 1.0 / (1.0 + fast_exp(-u2));
    (s, u2)
}

#[inline(always)]
fn gelu_fwd(x: f32) -> f32 {
    x * gelu_gate(x).0
}

/// d/dx [x * sigmoid(2u(x))] = s + 2 x s (1 - s) u'(x), u' = k0 (1 + 3 k1 x^2).
#[inline(always)]
fn gelu_grad(x: f32) -> f32 {
    let (s, _) = gelu_gate(x);
    s + 2.0 * x * s * (1.0 - s) * GELU_K0 * (1.0 + 3.0 * GELU_K1 * x * x)
}

/// gelu_tanh(x + b), x: [N, h], b: [h].
struct BiasGeluOp;

impl CustomOp2 for BiasGeluOp {
    fn name(&self) -> &'static str {
        "fact-bias-gelu"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = cslice(s1, l1, "bias_gelu x")?;
        let b = cslice(s2, l2, "bias_gelu b")?;
        let h = b.len();
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(h * ROWS_PER_TASK)
            .zip(x.par_chunks(h * ROWS_PER_TASK))
            .for_each(|(yc, xc)| {
                for (yr, xr) in yc.chunks_exact_mut(h).zip(xc.chunks_exact(h)) {
                    for ((o, &v), &bv) in yr.iter_mut().zip(xr).zip(b) {
                        *o = gelu_fwd(v + bv);
                    }
                }
            });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }
    fn bwd(
        &self,
        x: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = grad.contiguous()?;
        let n = x.elem_count();
        let h = b.elem_count();
        let flat = x.apply_op3_no_bwd(b, &g, &BiasGeluBwd)?;
        let dx = flat.narrow(0, 0, n)?.reshape(x.shape())?;
        let db = flat.narrow(0, n, h)?.reshape(b.shape())?;
        Ok((Some(dx), Some(db)))
    }
}

/// Output: flat [dx (N*h) | db (h)].
struct BiasGeluBwd;

impl CustomOp3 for BiasGeluBwd {
    fn name(&self) -> &'static str {
        "fact-bias-gelu-bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = cslice(s1, l1, "bias_gelu_bwd x")?;
        let b = cslice(s2, l2, "bias_gelu_bwd b")?;
        let g = cslice(s3, l3, "bias_gelu_bwd g")?;
        let h = b.len();
        let n = x.len();
        let mut dx = vec![0f32; n];
        // Per-task partial bias gradients, summed in task order (deterministic).
        let partials: Vec<Vec<f32>> = dx
            .par_chunks_mut(h * ROWS_PER_TASK)
            .zip(x.par_chunks(h * ROWS_PER_TASK))
            .zip(g.par_chunks(h * ROWS_PER_TASK))
            .map(|((oc, xc), gc)| {
                let mut db = vec![0f32; h];
                for ((o, xr), gr) in oc
                    .chunks_exact_mut(h)
                    .zip(xc.chunks_exact(h))
                    .zip(gc.chunks_exact(h))
                {
                    for i in 0..h {
                        let v = gr[i] * gelu_grad(xr[i] + b[i]);
                        o[i] = v;
                        db[i] += v;
                    }
                }
                db
            })
            .collect();
        let mut out = dx;
        out.reserve_exact(h);
        let mut db = vec![0f32; h];
        for p in &partials {
            for (a, &v) in db.iter_mut().zip(p) {
                *a += v;
            }
        }
        out.extend_from_slice(&db);
        let len = out.len();
        Ok((CpuStorage::F32(out), Shape::from(len)))
    }
}

/// gelu_tanh(x + b) with b broadcast over rows.
pub fn bias_gelu(x: &Tensor, b: &Tensor, k: Kernels) -> Result<Tensor> {
    match k {
        Kernels::Fused => x.contiguous()?.apply_op2(&b.contiguous()?, BiasGeluOp),
        _ => x.broadcast_add(b)?.gelu(),
    }
}

// --------------------------------------------------------------- masked MSE

/// sum(mask * (pred - target)^2) / max(sum(mask), 1); gradient w.r.t. pred only.
struct MaskedMseOp {
    inv_count: f32,
}

impl CustomOp3 for MaskedMseOp {
    fn name(&self) -> &'static str {
        "fact-masked-mse"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let p = cslice(s1, l1, "masked_mse pred")?;
        let t = cslice(s2, l2, "masked_mse target")?;
        let m = cslice(s3, l3, "masked_mse mask")?;
        let mut acc = 0f64;
        for ((&pv, &tv), &mv) in p.iter().zip(t).zip(m) {
            let e = pv - tv;
            acc += (mv * e * e) as f64;
        }
        Ok((
            CpuStorage::F32(vec![(acc as f32) * self.inv_count]),
            Shape::from(()),
        ))
    }
    fn bwd(
        &self,
        pred: &Tensor,
        target: &Tensor,
        mask: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = grad.to_dtype(DType::F32)?.to_scalar::<f32>()?;
        let factor = 2.0 * self.inv_count * g;
        let d = pred.apply_op3_no_bwd(target, mask, &MaskedMseBwd { factor })?;
        Ok((Some(d), None, None))
    }
}

struct MaskedMseBwd {
    factor: f32,
}

impl CustomOp3 for MaskedMseBwd {
    fn name(&self) -> &'static str {
        "fact-masked-mse-bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let p = cslice(s1, l1, "masked_mse_bwd pred")?;
        let t = cslice(s2, l2, "masked_mse_bwd target")?;
        let m = cslice(s3, l3, "masked_mse_bwd mask")?;
        let f = self.factor;
        let out: Vec<f32> = p
            .iter()
            .zip(t)
            .zip(m)
            .map(|((&pv, &tv), &mv)| f * mv * (pv - tv))
            .collect();
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// Masked mean squared error; `mask` is 0/1 f32 of the same shape, `count`
/// its sum (passed in because the caller already knows it on the host).
pub fn masked_mse(
    pred: &Tensor,
    target: &Tensor,
    mask: &Tensor,
    count: f64,
    k: Kernels,
) -> Result<Tensor> {
    let inv = 1.0 / count.max(1.0);
    match k {
        Kernels::Fused => pred.contiguous()?.apply_op3(
            &target.contiguous()?,
            &mask.contiguous()?,
            MaskedMseOp {
                inv_count: inv as f32,
            },
        ),
        _ => ((pred - target)?.sqr()? * mask)?.sum_all()? * inv,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_exp_is_accurate() {
        let mut worst = 0f64;
        let mut x = -90.0f32;
        while x < 88.0 {
            let want = (x as f64).exp();
            let got = fast_exp(x) as f64;
            if want > 1e-37 {
                worst = worst.max(((got - want) / want).abs());
            } else {
                assert!(got < 1e-30, "exp({x}) = {got}");
            }
            x += 0.01;
        }
        assert!(worst < 1e-6, "worst relative error {worst}");
    }

    #[test]
    fn gelu_matches_tanh_form_and_its_derivative() {
        for i in -400..400 {
            let x = i as f32 * 0.02;
            let u = GELU_K0 * (x + GELU_K1 * x * x * x);
            let want = 0.5 * x * (1.0 + u.tanh());
            assert!((gelu_fwd(x) - want).abs() < 1e-5, "gelu({x})");
            let h = 1e-2f64;
            let f = |v: f64| {
                let u = 0.797_884_560_8 * (v + 0.044_715 * v * v * v);
                0.5 * v * (1.0 + u.tanh())
            };
            let num = (f(x as f64 + h) - f(x as f64 - h)) / (2.0 * h);
            assert!((gelu_grad(x) as f64 - num).abs() < 1e-3, "gelu'({x})");
        }
    }
}
