//! Differentiable fused CPU kernels (f32, contiguous rows): RMSNorm, attention (scores, causal
//! mask, softmax and the weighted values in one op), RoPE, SwiGLU's `silu(g) * u` and a LoRA
//! projection (frozen weight plus delta). Training takes all of them; inference takes the
//! attention (ops.rs says which op runs where).
//!
//! candle's fused kernels record no backward pass (ops.rs), so training used to compose each
//! of these from several element-wise ops: each one a fresh buffer, a pass over memory and a
//! backward node, and the graph kept every intermediate alive until the backward pass, read or
//! not. Here each op is one pass with its rows split over rayon's pool, its backward is another
//! fused kernel, and it keeps only its inputs. `tests` checks values and gradients against the
//! composed ops (within 1e-6 relative).

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Whether `x` can take the fused path: CPU f32 (the composed ops serve other devices and
/// dtypes).
pub fn supported(x: &Tensor) -> bool {
    x.device().is_cpu() && x.dtype() == candle_core::DType::F32
}

/// Rows per rayon task: small rows are grouped so a task holds at least this many elements.
const MIN_TASK_ELEMS: usize = 16 * 1024;

fn rows_per_task(row_len: usize) -> usize {
    MIN_TASK_ELEMS.div_ceil(row_len.max(1))
}

fn slice<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        bail!("{op}: f32 only, got {:?}", s.dtype())
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => bail!("{op}: the input must be contiguous"),
    }
}

fn last_dim(l: &Layout, op: &str) -> Result<usize> {
    match l.dims().last() {
        Some(&n) if n > 0 => Ok(n),
        _ => bail!("{op}: empty last dimension in {:?}", l.shape()),
    }
}

fn same_shape(a: &Layout, b: &Layout, op: &str) -> Result<()> {
    if a.shape() != b.shape() {
        bail!("{op}: shapes {:?} and {:?} differ", a.shape(), b.shape())
    }
    Ok(())
}

/// An op over same-shaped contiguous f32 inputs that maps each last-dim row on its own:
/// `out[row] = f(row index, the inputs' rows)`, rows in parallel, the output of their shape.
fn rowwise<const K: usize>(
    op: &str,
    ins: [(&CpuStorage, &Layout); K],
    f: impl Fn(usize, [&[f32]; K], &mut [f32]) + Sync,
) -> Result<(CpuStorage, Shape)> {
    let layout = ins[0].1;
    let n = last_dim(layout, op)?;
    let mut rows = [&[][..]; K];
    for (row, (s, l)) in rows.iter_mut().zip(ins) {
        same_shape(layout, l, op)?;
        *row = slice(s, l, op)?;
    }
    let mut out = vec![0f32; rows[0].len()];
    out.par_chunks_mut(n)
        .enumerate()
        .with_min_len(rows_per_task(n))
        .for_each(|(r, o)| f(r, rows.map(|x| &x[r * n..(r + 1) * n]), o));
    Ok((CpuStorage::F32(out), layout.shape().clone()))
}

// ---- RMSNorm --------------------------------------------------------------------------------

/// `x / sqrt(mean(x^2) + eps) * w` over the last dim, as `candle_nn::ops::rms_norm_slow`.
pub fn rms_norm(x: &Tensor, w: &Tensor, eps: f32) -> Result<Tensor> {
    x.contiguous()?.apply_op2(&w.contiguous()?, RmsNorm { eps })
}

struct RmsNorm {
    eps: f32,
}

fn rms_denominator(x: &[f32], eps: f32) -> f32 {
    (x.iter().map(|v| v * v).sum::<f32>() / x.len() as f32 + eps).sqrt()
}

fn norm_weight<'a>(w: &'a CpuStorage, wl: &Layout, n: usize, op: &str) -> Result<&'a [f32]> {
    let w = slice(w, wl, op)?;
    if w.len() != n {
        bail!("{op}: weight has {} entries for rows of {n}", w.len())
    }
    Ok(w)
}

impl CustomOp2 for RmsNorm {
    fn name(&self) -> &'static str {
        "fused-rms-norm"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        xl: &Layout,
        w: &CpuStorage,
        wl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let w = norm_weight(w, wl, last_dim(xl, self.name())?, self.name())?;
        let eps = self.eps;
        rowwise(self.name(), [(x, xl)], |_, [x], y| {
            let d = rms_denominator(x, eps);
            for ((y, x), w) in y.iter_mut().zip(x).zip(w) {
                *y = x / d * w;
            }
        })
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        let dx = x.apply_op3_no_bwd(w, &g, &RmsNormGradX { eps: self.eps })?;
        // A frozen norm (LoRA) needs no weight gradient; pretraining's Var weights do.
        let dw = if w.track_op() {
            Some(x.apply_op2_no_bwd(&g, &RmsNormGradW { eps: self.eps })?)
        } else {
            None
        };
        Ok((Some(dx), dw))
    }
}

/// `dx = (g w - xhat mean(g w xhat)) / d` with `xhat = x / d`.
struct RmsNormGradX {
    eps: f32,
}

impl CustomOp3 for RmsNormGradX {
    fn name(&self) -> &'static str {
        "fused-rms-norm-grad-x"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        xl: &Layout,
        w: &CpuStorage,
        wl: &Layout,
        g: &CpuStorage,
        gl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let n = last_dim(xl, self.name())?;
        let w = norm_weight(w, wl, n, self.name())?;
        let eps = self.eps;
        rowwise(self.name(), [(x, xl), (g, gl)], |_, [x, g], dx| {
            let d = rms_denominator(x, eps);
            let dot: f32 = x.iter().zip(g).zip(w).map(|((x, g), w)| g * w * x).sum();
            let c = dot / (d * d * n as f32);
            for (((dx, x), g), w) in dx.iter_mut().zip(x).zip(g).zip(w) {
                *dx = (g * w - x * c) / d;
            }
        })
    }
}

/// `dw = sum over rows of g xhat`.
struct RmsNormGradW {
    eps: f32,
}

impl CustomOp2 for RmsNormGradW {
    fn name(&self) -> &'static str {
        "fused-rms-norm-grad-w"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        xl: &Layout,
        g: &CpuStorage,
        gl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        same_shape(xl, gl, self.name())?;
        let n = last_dim(xl, self.name())?;
        let (x, g) = (slice(x, xl, self.name())?, slice(g, gl, self.name())?);
        let eps = self.eps;
        // Partial sums over fixed blocks of rows, added in block order: the same sums in the
        // same order on every run and thread count (rayon's own fold splits where it steals).
        let rows = rows_per_task(n) * n;
        let partials: Vec<Vec<f32>> = x
            .par_chunks(rows)
            .zip(g.par_chunks(rows))
            .map(|(x, g)| {
                let mut acc = vec![0f32; n];
                for (x, g) in x.chunks(n).zip(g.chunks(n)) {
                    let d = rms_denominator(x, eps);
                    for ((a, x), g) in acc.iter_mut().zip(x).zip(g) {
                        *a += g * (x / d);
                    }
                }
                acc
            })
            .collect();
        let mut dw = vec![0f32; n];
        for p in &partials {
            dw.iter_mut().zip(p).for_each(|(a, b)| *a += b);
        }
        Ok((CpuStorage::F32(dw), Shape::from(n)))
    }
}

// ---- RoPE -----------------------------------------------------------------------------------

/// Rotate-half RoPE on `(batch, heads, seq, head_dim)` with `cos`/`sin` of `(seq, head_dim/2)`,
/// as `candle_nn::rotary_emb::rope_slow`.
pub fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &cos.contiguous()?,
        &sin.contiguous()?,
        Rope { inverse: false },
    )
}

/// The rotation by each position's angle; its transpose (the backward) rotates by minus the
/// angle, i.e. the same kernel with `sin` negated.
struct Rope {
    inverse: bool,
}

impl CustomOp3 for Rope {
    fn name(&self) -> &'static str {
        "fused-rope"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        xl: &Layout,
        cos: &CpuStorage,
        cl: &Layout,
        sin: &CpuStorage,
        sl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (t, d) = match xl.dims() {
            [_, _, t, d] if d % 2 == 0 => (*t, *d),
            dims => bail!("{}: x must be (b, h, t, even d), got {dims:?}", self.name()),
        };
        let half = d / 2;
        same_shape(cl, sl, self.name())?;
        if cl.dims() != [t, half] {
            bail!(
                "{}: cos/sin are {:?}, need ({t}, {half})",
                self.name(),
                cl.dims()
            )
        }
        let (cos, sin) = (slice(cos, cl, self.name())?, slice(sin, sl, self.name())?);
        let sign = if self.inverse { -1.0 } else { 1.0 };
        rowwise(self.name(), [(x, xl)], |r, [x], y| {
            let pos = r % t;
            let (c, s) = (&cos[pos * half..][..half], &sin[pos * half..][..half]);
            let (x1, x2) = x.split_at(half);
            let (y1, y2) = y.split_at_mut(half);
            for j in 0..half {
                let s = sign * s[j];
                y1[j] = x1[j] * c[j] - x2[j] * s;
                y2[j] = x2[j] * c[j] + x1[j] * s;
            }
        })
    }

    fn bwd(
        &self,
        _x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let inverse = Rope {
            inverse: !self.inverse,
        };
        let dx = g.contiguous()?.apply_op3_no_bwd(cos, sin, &inverse)?;
        Ok((Some(dx), None, None))
    }
}

// ---- SwiGLU ---------------------------------------------------------------------------------

/// `silu(g) * u`, the Llama MLP's gate, as `g.silu()? * u`.
pub fn silu_mul(g: &Tensor, u: &Tensor) -> Result<Tensor> {
    g.contiguous()?.apply_op2(&u.contiguous()?, SiluMul)
}

struct SiluMul;

fn sigmoid(v: f32) -> f32 {
    1.0 / (1.0 + (-v).exp())
}

impl CustomOp2 for SiluMul {
    fn name(&self) -> &'static str {
        "fused-silu-mul"
    }

    fn cpu_fwd(
        &self,
        g: &CpuStorage,
        gl: &Layout,
        u: &CpuStorage,
        ul: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        rowwise(self.name(), [(g, gl), (u, ul)], |_, [g, u], y| {
            for ((y, g), u) in y.iter_mut().zip(g).zip(u) {
                // candle's silu: v / (1 + exp(-v)).
                *y = g / (1.0 + (-g).exp()) * u;
            }
        })
    }

    fn bwd(
        &self,
        g: &Tensor,
        u: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dy = dy.contiguous()?;
        let grad = |wrt_gate| {
            if (if wrt_gate { g } else { u }).track_op() {
                g.apply_op3_no_bwd(u, &dy, &SiluMulGrad { wrt_gate })
                    .map(Some)
            } else {
                Ok(None)
            }
        };
        Ok((grad(true)?, grad(false)?))
    }
}

/// `dg = dy u sigmoid(g) (1 + g (1 - sigmoid(g)))` or `du = dy silu(g)`.
struct SiluMulGrad {
    wrt_gate: bool,
}

impl CustomOp3 for SiluMulGrad {
    fn name(&self) -> &'static str {
        "fused-silu-mul-grad"
    }

    fn cpu_fwd(
        &self,
        g: &CpuStorage,
        gl: &Layout,
        u: &CpuStorage,
        ul: &Layout,
        dy: &CpuStorage,
        dl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let wrt_gate = self.wrt_gate;
        rowwise(
            self.name(),
            [(g, gl), (u, ul), (dy, dl)],
            |_, [g, u, dy], out| {
                for (((o, g), u), dy) in out.iter_mut().zip(g).zip(u).zip(dy) {
                    let s = sigmoid(*g);
                    *o = if wrt_gate {
                        dy * u * s * (1.0 + g * (1.0 - s))
                    } else {
                        dy * g * s
                    };
                }
            },
        )
    }
}

// ---- attention ------------------------------------------------------------------------------

/// `softmax(q k^T * scale) v` per head, for `q` of `(b, h, t, d)` and `k`, `v` of `(b, kv, s, d)`
/// with `h` a multiple of `kv` (query head `i` reads kv head `i / (h / kv)`, HF's `repeat_kv`
/// without the copy). With `causal = Some(past)` the `t` queries sit at positions
/// `past..past + t` and query `i` sees keys `0..=past + i` only.
///
/// One rayon task per (batch, head) runs its three small GEMMs single-threaded; candle's
/// batched matmul runs them one after another, each split over the pool. The `(t, s)`
/// probabilities live in the task's scratch only: the backward recomputes them from `q` and
/// `k` (as flash attention does), so training keeps no `(b, h, t, s)` tensor per layer.
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f32,
    causal: Option<usize>,
) -> Result<Tensor> {
    q.contiguous()?.apply_op3(
        &k.contiguous()?,
        &v.contiguous()?,
        Attention { scale, causal },
    )
}

struct Attention {
    scale: f32,
    causal: Option<usize>,
}

/// The sizes of one attention call, checked.
#[derive(Clone, Copy)]
struct Dims {
    b: usize,
    h: usize,
    kv: usize,
    t: usize,
    s: usize,
    d: usize,
}

impl Dims {
    /// The sizes of `[q, k, v]`, checked, and their data.
    fn read<'a>(
        [(q, ql), (k, kl), (v, vl)]: [(&'a CpuStorage, &Layout); 3],
        op: &str,
    ) -> Result<(Self, [&'a [f32]; 3])> {
        let (&[b, h, t, d], &[kb, kv, s, kd]) = (ql.dims(), kl.dims()) else {
            bail!(
                "{op}: q and k must be 4-D, got {:?} and {:?}",
                ql.dims(),
                kl.dims()
            )
        };
        same_shape(kl, vl, op)?;
        if kb != b || kd != d || kv == 0 || h % kv != 0 || t == 0 || s == 0 {
            bail!("{op}: q {:?} does not fit k/v {:?}", ql.dims(), kl.dims())
        }
        let data = [slice(q, ql, op)?, slice(k, kl, op)?, slice(v, vl, op)?];
        Ok((Self { b, h, kv, t, s, d }, data))
    }

    /// The kv head that query head `qh` (counted over batch and heads) reads.
    fn kv_of(&self, qh: usize) -> usize {
        (qh / self.h) * self.kv + (qh % self.h) / (self.h / self.kv)
    }
}

/// `dst (m x n) = beta * lhs (m x k) @ rhs (k x n) (+ dst if accumulate)`. Strides are (row,
/// column) in elements. Single-threaded unless `par` says otherwise: in attention the caller's
/// rayon task is the unit of parallelism.
#[allow(clippy::too_many_arguments)]
fn gemm_into(
    dst: &mut [f32],
    (m, n, k): (usize, usize, usize),
    lhs: &[f32],
    (lhs_rs, lhs_cs): (usize, usize),
    rhs: &[f32],
    (rhs_rs, rhs_cs): (usize, usize),
    beta: f32,
    accumulate: bool,
    par: gemm::Parallelism,
) {
    assert!(dst.len() >= m * n, "gemm_into: destination too small");
    let last = |rs: usize, cs: usize, rows: usize, cols: usize| (rows - 1) * rs + (cols - 1) * cs;
    assert!(
        lhs.len() > last(lhs_rs, lhs_cs, m, k),
        "gemm_into: lhs too small"
    );
    assert!(
        rhs.len() > last(rhs_rs, rhs_cs, k, n),
        "gemm_into: rhs too small"
    );
    // Safety: the asserts above keep every index the strides reach inside the slices.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.as_ptr(),
            lhs_cs as isize,
            lhs_rs as isize,
            rhs.as_ptr(),
            rhs_cs as isize,
            rhs_rs as isize,
            1.0,
            beta,
            false,
            false,
            false,
            par,
        )
    }
}

impl Attention {
    /// The probabilities of query head `qh` into `p` (t x s): scaled scores, masked softmax.
    fn probs(&self, dims: Dims, q: &[f32], k: &[f32], p: &mut [f32]) {
        let Dims { t, s, d, .. } = dims;
        gemm_into(p, (t, s, d), q, (d, 1), k, (1, d), self.scale, false, ONE);
        for (i, row) in p.chunks_mut(s).enumerate() {
            let seen = self.causal.map_or(s, |past| (past + i + 1).min(s));
            let (row, hidden) = row.split_at_mut(seen);
            hidden.fill(0.0);
            let m = row.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
            row.iter_mut().for_each(|v| *v = (*v - m).exp());
            let sum: f32 = row.iter().sum();
            row.iter_mut().for_each(|v| *v /= sum);
        }
    }
}

/// One thread per GEMM: the attention's tasks run in parallel themselves.
const ONE: gemm::Parallelism = gemm::Parallelism::None;

/// Head `i`'s block of a `(.., rows, d)` buffer.
fn head(x: &[f32], i: usize, rows: usize, d: usize) -> &[f32] {
    &x[i * rows * d..(i + 1) * rows * d]
}

impl CustomOp3 for Attention {
    fn name(&self) -> &'static str {
        "fused-attention"
    }

    fn cpu_fwd(
        &self,
        q: &CpuStorage,
        ql: &Layout,
        k: &CpuStorage,
        kl: &Layout,
        v: &CpuStorage,
        vl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (dims, [q, k, v]) = Dims::read([(q, ql), (k, kl), (v, vl)], self.name())?;
        let Dims { t, s, d, .. } = dims;
        let mut out = vec![0f32; q.len()];
        out.par_chunks_mut(t * d).enumerate().for_each_init(
            || vec![0f32; t * s],
            |p, (qh, o)| {
                let kvh = dims.kv_of(qh);
                self.probs(dims, head(q, qh, t, d), head(k, kvh, s, d), p);
                gemm_into(
                    o,
                    (t, d, s),
                    p,
                    (s, 1),
                    head(v, kvh, s, d),
                    (d, 1),
                    1.0,
                    false,
                    ONE,
                );
            },
        );
        Ok((CpuStorage::F32(out), ql.shape().clone()))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let op = AttentionGrad {
            fwd: Attention {
                scale: self.scale,
                causal: self.causal,
            },
            grad: grad.contiguous()?,
        };
        let packed = q.apply_op3_no_bwd(k, v, &op)?;
        let (nq, nk) = (q.elem_count(), k.elem_count());
        let dq = packed.narrow(0, 0, nq)?.reshape(q.shape())?;
        let dk = packed.narrow(0, nq, nk)?.reshape(k.shape())?;
        let dv = packed.narrow(0, nq + nk, nk)?.reshape(v.shape())?;
        Ok((Some(dq), Some(dk), Some(dv)))
    }
}

/// The gradients of [`Attention`] for the output gradient `grad`, packed as `[dq | dk | dv]`.
struct AttentionGrad {
    fwd: Attention,
    grad: Tensor,
}

impl CustomOp3 for AttentionGrad {
    fn name(&self) -> &'static str {
        "fused-attention-grad"
    }

    fn cpu_fwd(
        &self,
        q: &CpuStorage,
        ql: &Layout,
        k: &CpuStorage,
        kl: &Layout,
        v: &CpuStorage,
        vl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (dims, [q, k, v]) = Dims::read([(q, ql), (k, kl), (v, vl)], self.name())?;
        let Dims { b, h, kv, t, s, d } = dims;
        let name = self.name();
        let (storage, gl) = self.grad.storage_and_layout();
        let candle_core::Storage::Cpu(g) = &*storage else {
            bail!("{name}: the gradient is not on the CPU")
        };
        let g = slice(g, gl, name)?;
        if gl.dims() != ql.dims() {
            bail!("{name}: gradient {:?} for q {:?}", gl.dims(), ql.dims())
        }
        let scale = self.fwd.scale;
        // Per query head: dq, and its share of dk and dv (summed over each kv group below).
        let mut dq = vec![0f32; q.len()];
        let mut dk_h = vec![0f32; b * h * s * d];
        let mut dv_h = vec![0f32; b * h * s * d];
        dq.par_chunks_mut(t * d)
            .zip(dk_h.par_chunks_mut(s * d))
            .zip(dv_h.par_chunks_mut(s * d))
            .enumerate()
            .for_each_init(
                || (vec![0f32; t * s], vec![0f32; t * s]),
                |(p, dp), (qh, ((dq, dk), dv))| {
                    let kvh = dims.kv_of(qh);
                    let (qm, km, vm) = (head(q, qh, t, d), head(k, kvh, s, d), head(v, kvh, s, d));
                    let gm = head(g, qh, t, d);
                    self.fwd.probs(dims, qm, km, p);
                    // dv = p^T g; dp = g v^T.
                    gemm_into(dv, (s, d, t), p, (1, s), gm, (d, 1), 1.0, false, ONE);
                    gemm_into(dp, (t, s, d), gm, (d, 1), vm, (1, d), 1.0, false, ONE);
                    // dscores = scale p (dp - rowsum(dp p)); masked entries have p = 0.
                    for (pr, dr) in p.chunks(s).zip(dp.chunks_mut(s)) {
                        let dot: f32 = pr.iter().zip(dr.iter()).map(|(p, g)| p * g).sum();
                        for (g, p) in dr.iter_mut().zip(pr) {
                            *g = scale * p * (*g - dot);
                        }
                    }
                    // dq = ds k; dk = ds^T q.
                    gemm_into(dq, (t, d, s), dp, (s, 1), km, (d, 1), 1.0, false, ONE);
                    gemm_into(dk, (s, d, t), dp, (1, s), qm, (d, 1), 1.0, false, ONE);
                },
            );
        let rep = h / kv;
        let group = |per_head: &[f32]| -> Vec<f32> {
            let mut out = vec![0f32; b * kv * s * d];
            out.par_chunks_mut(s * d).enumerate().for_each(|(kvh, o)| {
                let first = (kvh / kv) * h + (kvh % kv) * rep;
                for qh in first..first + rep {
                    o.iter_mut()
                        .zip(head(per_head, qh, s, d))
                        .for_each(|(o, x)| *o += x);
                }
            });
            out
        };
        let (dk, dv) = (group(&dk_h), group(&dv_h));
        let mut packed = dq;
        packed.extend_from_slice(&dk);
        packed.extend_from_slice(&dv);
        let n = packed.len();
        Ok((CpuStorage::F32(packed), Shape::from(n)))
    }
}

// ---- LoRA projection ------------------------------------------------------------------------

/// `x @ w.T + scale * h @ up.T` for 2-D `x` (rows, in), a frozen `w` (out, in), the adapter's
/// rank-r activations `h` (rows, r) and its up factor `up` (out, r): a LoRA projection in one
/// op. The composed form keeps the frozen output and the delta alive until the backward pass,
/// two (rows, out) tensors per adapted projection that the backward never reads; this op keeps
/// only its inputs.
pub fn lora_linear(x: &Tensor, w: &Tensor, h: &Tensor, up: &Tensor, scale: f32) -> Result<Tensor> {
    let op = LoraLinear {
        w: w.contiguous()?,
        scale,
    };
    x.contiguous()?
        .apply_op3(&h.contiguous()?, &up.contiguous()?, op)
}

struct LoraLinear {
    w: Tensor,
    scale: f32,
}

impl CustomOp3 for LoraLinear {
    fn name(&self) -> &'static str {
        "fused-lora-linear"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        xl: &Layout,
        h: &CpuStorage,
        hl: &Layout,
        up: &CpuStorage,
        ul: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let name = self.name();
        let (storage, wl) = self.w.storage_and_layout();
        let candle_core::Storage::Cpu(w) = &*storage else {
            bail!("{name}: the weight is not on the CPU")
        };
        let (&[rows, k], &[hr, r], &[out, ur], &[wo, wk]) =
            (xl.dims(), hl.dims(), ul.dims(), wl.dims())
        else {
            bail!("{name}: x, h, up and w must be 2-D")
        };
        if hr != rows || ur != r || wo != out || wk != k {
            bail!(
                "{name}: x {:?}, h {:?}, up {:?} and w {:?} do not fit",
                xl.dims(),
                hl.dims(),
                ul.dims(),
                wl.dims()
            )
        }
        let (x, h, up, w) = (
            slice(x, xl, name)?,
            slice(h, hl, name)?,
            slice(up, ul, name)?,
            slice(w, wl, name)?,
        );
        let par = match candle_core::utils::get_num_threads() {
            1 => gemm::Parallelism::None,
            n => gemm::Parallelism::Rayon(n),
        };
        let mut y = vec![0f32; rows * out];
        // y = x w^T, then y += scale h up^T.
        gemm_into(
            &mut y,
            (rows, out, k),
            x,
            (k, 1),
            w,
            (1, k),
            1.0,
            false,
            par,
        );
        gemm_into(
            &mut y,
            (rows, out, r),
            h,
            (r, 1),
            up,
            (1, r),
            self.scale,
            true,
            par,
        );
        Ok((CpuStorage::F32(y), (rows, out).into()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        h: &Tensor,
        up: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        let scaled = |t: Tensor| {
            if self.scale == 1.0 {
                Ok(t)
            } else {
                t * self.scale as f64
            }
        };
        // Detached: `h` and `up` are tracked, and gradients that recorded a graph kept each
        // step's forward alive after the step (peak RSS grew ~500 MB per step on the 256M;
        // candle detaches only the incoming gradient).
        let (hd, upd) = (h.detach(), up.detach());
        // Only what is upstream of a Var: the first layer's input and a frozen factor need none.
        let dx = x.track_op().then(|| g.matmul(&self.w)).transpose()?;
        let dh = h.track_op().then(|| scaled(g.matmul(&upd)?)).transpose()?;
        let dup = up
            .track_op()
            .then(|| scaled(g.t()?.matmul(&hd)?))
            .transpose()?;
        Ok((dx, dh, dup))
    }
}

#[cfg(test)]
mod tests;
