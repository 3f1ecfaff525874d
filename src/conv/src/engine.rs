//! Slice-level convolution kernels: packed im2col / col2im over tiles of output rows feeding
//! the `gemm` crate. Everything is expressed as a 3-D convolution on NCDHW data; 2-D callers
//! use a depth of 1.

use crate::geom::{num_threads, Geom, Parallel, SyncPtr};
use crate::implicit::{
    conv_fwd_implicit, conv_fwd_implicit_on, data_as_forward, leaky_relu, rows_per_item, Padded,
};
use crate::micro::{self, BLayout, Mat};
use crate::slab::conv_fwd_slabs;
use gemm::{gemm, Parallelism};
use rayon::prelude::*;
use std::any::TypeId;

/// Scalar types the kernels run on (f32 for speed, f64 for finite-difference checks).
pub trait Elem:
    Copy
    + Send
    + Sync
    + 'static
    + std::ops::Add<Output = Self>
    + std::ops::AddAssign
    + std::ops::Mul<Output = Self>
{
    /// Additive identity.
    const ZERO: Self;
    /// Multiplicative identity.
    const ONE: Self;
}

impl Elem for f32 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
}

impl Elem for f64 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
}

/// `s` as f32 when `T` is f32 and a register-blocked kernel (AVX-512 or AVX2) is available.
fn fast_f32<T: Elem>(s: &[T]) -> Option<&[f32]> {
    if TypeId::of::<T>() == TypeId::of::<f32>() && micro::enabled() {
        // SAFETY: T is f32.
        Some(unsafe { std::slice::from_raw_parts(s.as_ptr().cast::<f32>(), s.len()) })
    } else {
        None
    }
}

/// `v` as `Vec<T>`; only called where [`fast_f32`] established that `T` is f32.
fn from_f32<T: Elem>(v: Vec<f32>) -> Vec<T> {
    assert_eq!(TypeId::of::<T>(), TypeId::of::<f32>());
    let mut v = std::mem::ManuallyDrop::new(v);
    // SAFETY: T is f32, so layout, length and capacity carry over unchanged.
    unsafe { Vec::from_raw_parts(v.as_mut_ptr().cast::<T>(), v.len(), v.capacity()) }
}

/// Output positions `o` along one axis whose input tap `o*s + k - p` lies in `[0, i)`.
fn valid_range(o: usize, s: usize, k: usize, p: usize, i: usize) -> (usize, usize) {
    let lo = if p > k { (p - k).div_ceil(s) } else { 0 }.min(o);
    let hi = if i + p > k {
        (i + p - k).div_ceil(s)
    } else {
        0
    }
    .min(o);
    (lo, hi.max(lo))
}

/// Signed input coordinate of output `o`, tap `k`; `None` when it falls in the zero padding.
#[inline]
fn tap(o: usize, s: usize, k: usize, p: usize, i: usize) -> Option<usize> {
    let v = (o * s + k).checked_sub(p)?;
    (v < i).then_some(v)
}

/// A range of output rows `[r0, r1)`.
#[derive(Clone, Copy)]
struct Tile {
    r0: usize,
    r1: usize,
}

impl Tile {
    fn cols(&self, ow: usize) -> usize {
        (self.r1 - self.r0) * ow
    }
}

/// Packs `nch` channels of one image `x` (`[nch, D, H, W]`, already offset to the first
/// channel) into `col` as a `(nch*kvol) x tile_cols` row-major matrix.
fn im2col<T: Elem>(g: &Geom, x: &[T], nch: usize, t: Tile, col: &mut [T]) {
    let [id, ih, iw] = g.i;
    let [_, oh, ow] = g.o;
    let [kd, kh, kw] = g.k;
    let [sd, sh, sw] = g.s;
    let [pd, ph, pw] = g.p;
    let pt = t.cols(ow);
    let plane = ih * iw;
    let vol = id * plane;
    for c in 0..nch {
        let xc = &x[c * vol..][..vol];
        for kz in 0..kd {
            for ky in 0..kh {
                for kx in 0..kw {
                    let row = ((c * kd + kz) * kh + ky) * kw + kx;
                    let dst = &mut col[row * pt..][..pt];
                    let (lo, hi) = valid_range(ow, sw, kx, pw, iw);
                    for r in t.r0..t.r1 {
                        let d = &mut dst[(r - t.r0) * ow..][..ow];
                        let (iz, iy) =
                            match (tap(r / oh, sd, kz, pd, id), tap(r % oh, sh, ky, ph, ih)) {
                                (Some(a), Some(b)) => (a, b),
                                _ => {
                                    d.fill(T::ZERO);
                                    continue;
                                }
                            };
                        let src = &xc[iz * plane + iy * iw..][..iw];
                        d[..lo].fill(T::ZERO);
                        d[hi..].fill(T::ZERO);
                        if lo < hi {
                            let s0 = lo * sw + kx - pw;
                            if sw == 1 {
                                d[lo..hi].copy_from_slice(&src[s0..s0 + hi - lo]);
                            } else {
                                for (j, v) in d[lo..hi].iter_mut().enumerate() {
                                    *v = src[s0 + j * sw];
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Adjoint of [`im2col`]: scatter-adds the `(nch*kvol) x tile_cols` matrix `col` into `nch`
/// channels of one image `x`.
fn col2im<T: Elem>(g: &Geom, x: &mut [T], nch: usize, t: Tile, col: &[T]) {
    let [id, ih, iw] = g.i;
    let [_, oh, ow] = g.o;
    let [kd, kh, kw] = g.k;
    let [sd, sh, sw] = g.s;
    let [pd, ph, pw] = g.p;
    let pt = t.cols(ow);
    let plane = ih * iw;
    let vol = id * plane;
    for c in 0..nch {
        let xc = &mut x[c * vol..][..vol];
        for kz in 0..kd {
            for ky in 0..kh {
                for kx in 0..kw {
                    let row = ((c * kd + kz) * kh + ky) * kw + kx;
                    let srcm = &col[row * pt..][..pt];
                    let (lo, hi) = valid_range(ow, sw, kx, pw, iw);
                    if lo >= hi {
                        continue;
                    }
                    for r in t.r0..t.r1 {
                        let (iz, iy) =
                            match (tap(r / oh, sd, kz, pd, id), tap(r % oh, sh, ky, ph, ih)) {
                                (Some(a), Some(b)) => (a, b),
                                _ => continue,
                            };
                        let s = &srcm[(r - t.r0) * ow..][..ow];
                        let d = &mut xc[iz * plane + iy * iw..][..iw];
                        let d0 = lo * sw + kx - pw;
                        if sw == 1 {
                            for (a, b) in d[d0..d0 + hi - lo].iter_mut().zip(&s[lo..hi]) {
                                *a += *b;
                            }
                        } else {
                            for (j, b) in s[lo..hi].iter().enumerate() {
                                d[d0 + j * sw] += *b;
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Forward convolution: `y[n, co] = b[co] + sum w[co, ci, k] * x[n, ci, o*s + k - p]`.
pub fn conv_fwd<T: Elem>(g: &Geom, x: &[T], w: &[T], b: Option<&[T]>) -> Vec<T> {
    if let (Some(xf), Some(wf)) = (fast_f32(x), fast_f32(w)) {
        return from_f32(conv_fwd_implicit(g, xf, wf, b.and_then(fast_f32)));
    }
    let (isz, osz, kc) = (g.isz(), g.osz(), g.kc());
    let (cin_g, cout_g, ow) = (g.cin_g(), g.cout_g(), g.o[2]);
    let mut y = vec![T::ZERO; g.n * g.cout * osz];
    let rows = g.rows();
    let rpt = g.rows_per_tile(kc, std::mem::size_of::<T>());
    let ntiles = rows.div_ceil(rpt);
    let items = g.n * g.groups * ntiles;
    let yp = SyncPtr(y.as_mut_ptr());
    (0..items)
        .into_par_iter()
        .for_each_init(Vec::<T>::new, |col, it| {
            let ti = it % ntiles;
            let gi = (it / ntiles) % g.groups;
            let n = it / ntiles / g.groups;
            let t = Tile {
                r0: ti * rpt,
                r1: ((ti + 1) * rpt).min(rows),
            };
            let pt = t.cols(ow);
            let xs = &x[(n * g.cin + gi * cin_g) * isz..][..cin_g * isz];
            col.resize(kc * pt, T::ZERO);
            im2col(g, xs, cin_g, t, col);
            let c0 = gi * cout_g;
            // SAFETY: item (n, gi, ti) alone writes rows c0..c0+cout_g, columns of tile ti.
            unsafe {
                let dst = yp.get().add((n * g.cout + c0) * osz + t.r0 * ow);
                if let Some(b) = b {
                    for co in 0..cout_g {
                        std::slice::from_raw_parts_mut(dst.add(co * osz), pt).fill(b[c0 + co]);
                    }
                }
                gemm(
                    cout_g,
                    pt,
                    kc,
                    dst,
                    1,
                    osz as isize,
                    b.is_some(),
                    w.as_ptr().add(c0 * kc),
                    1,
                    kc as isize,
                    col.as_ptr(),
                    1,
                    pt as isize,
                    T::ONE,
                    T::ONE,
                    false,
                    false,
                    false,
                    Parallelism::None,
                );
            }
        });
    y
}

/// Input gradient of [`conv_fwd`] (= transposed convolution of `dy` with the same weights),
/// plus an optional per-input-channel bias (the transposed convolution's own bias).
/// Each task owns a disjoint range of input channels, so col2im needs no synchronisation.
pub fn conv_bwd_data<T: Elem>(g: &Geom, dy: &[T], w: &[T], b: Option<&[T]>) -> Vec<T> {
    if let (Some(dyf), Some(wf), true) = (fast_f32(dy), fast_f32(w), g.s == [1; 3]) {
        if (0..3).all(|a| g.p[a] < g.k[a]) {
            return from_f32(data_as_forward(g, dyf, wf, b.and_then(fast_f32)));
        }
    }
    let (isz, osz, kc, kvol) = (g.isz(), g.osz(), g.kc(), g.kvol());
    let (cin_g, cout_g, ow) = (g.cin_g(), g.cout_g(), g.o[2]);
    let mut dx = vec![T::ZERO; g.n * g.cin * isz];
    let want = (2 * num_threads())
        .div_ceil(g.n * g.groups)
        .clamp(1, cin_g.max(1));
    let chunk = cin_g.div_ceil(want).max(1);
    let nchunks = cin_g.div_ceil(chunk);
    let rows = g.rows();
    let rpt = g.rows_per_tile(chunk * kvol, std::mem::size_of::<T>());
    let ntiles = rows.div_ceil(rpt);
    let items = g.n * g.groups * nchunks;
    let dxp = SyncPtr(dx.as_mut_ptr());
    (0..items)
        .into_par_iter()
        .for_each_init(Vec::<T>::new, |col, it| {
            let ci = it % nchunks;
            let gi = (it / nchunks) % g.groups;
            let n = it / nchunks / g.groups;
            let c0 = ci * chunk;
            let clen = chunk.min(cin_g - c0);
            let ch0 = gi * cin_g + c0;
            // SAFETY: item (n, gi, ci) alone owns channels ch0..ch0+clen of image n.
            let dxs = unsafe {
                std::slice::from_raw_parts_mut(dxp.get().add((n * g.cin + ch0) * isz), clen * isz)
            };
            // Always written before col2im reads it: reading the untouched calloc pages first
            // would fault each page twice (zero page, then copy on write).
            for (c, plane) in dxs.chunks_mut(isz).enumerate() {
                plane.fill(b.map_or(T::ZERO, |b| b[ch0 + c]));
            }
            let mrows = clen * kvol;
            let pack = fast_f32(w).map(|wf| {
                micro::pack_a(
                    &wf[gi * cout_g * kc + c0 * kvol..],
                    mrows,
                    cout_g,
                    1,
                    kc,
                    rpt * ow,
                )
            });
            for ti in 0..ntiles {
                let t = Tile {
                    r0: ti * rpt,
                    r1: ((ti + 1) * rpt).min(rows),
                };
                let pt = t.cols(ow);
                col.resize(mrows * pt, T::ZERO);
                let dyp = dy[(n * g.cout + gi * cout_g) * osz + t.r0 * ow..].as_ptr();
                // SAFETY: all pointers stay within w, dy and col for the given strides.
                unsafe {
                    if let Some(pa) = &pack {
                        let c = Mat {
                            ptr: col.as_mut_ptr().cast::<f32>(),
                            ld: pt,
                        };
                        micro::gemm_packed(
                            pa,
                            mrows,
                            cout_g,
                            dyp.cast::<f32>(),
                            BLayout::Rows(osz),
                            &c,
                            pt,
                            micro::Store::default(),
                        );
                        col2im(g, dxs, clen, t, &col[..mrows * pt]);
                        continue;
                    }
                    gemm(
                        mrows,
                        pt,
                        cout_g,
                        col.as_mut_ptr(),
                        1,
                        pt as isize,
                        false,
                        w.as_ptr().add(gi * cout_g * kc + c0 * kvol),
                        kc as isize,
                        1,
                        dyp,
                        1,
                        osz as isize,
                        T::ZERO,
                        T::ONE,
                        false,
                        false,
                        false,
                        Parallelism::None,
                    );
                }
                col2im(g, dxs, clen, t, &col[..mrows * pt]);
            }
        });
    dx
}

/// Weight gradient of [`conv_fwd`]: `dw[co, ci, k] = sum dy[n, co, o] * x[n, ci, o*s + k - p]`.
/// Work is cut into a fixed number of parts, each with its own accumulator, summed in order:
/// the result does not depend on thread scheduling.
pub fn conv_bwd_weight<T: Elem>(g: &Geom, x: &[T], dy: &[T]) -> Vec<T> {
    if let (Some(xf), Some(dyf)) = (fast_f32(x), fast_f32(dy)) {
        let dw = conv_bwd_weight_f32(g, xf, dyf);
        // SAFETY: T is f32 (fast_f32 succeeded); same layout and length.
        let mut dw = std::mem::ManuallyDrop::new(dw);
        return unsafe {
            Vec::from_raw_parts(dw.as_mut_ptr().cast::<T>(), dw.len(), dw.capacity())
        };
    }
    let (isz, osz, kc) = (g.isz(), g.osz(), g.kc());
    let (cin_g, cout_g, ow) = (g.cin_g(), g.cout_g(), g.o[2]);
    let wsize = g.cout * kc;
    let rows = g.rows();
    let rpt = g.rows_per_tile(kc, std::mem::size_of::<T>());
    let ntiles = rows.div_ceil(rpt);
    let items = g.n * g.groups * ntiles;
    let nparts = items.min(4 * num_threads()).max(1);
    let parts: Vec<Vec<T>> = (0..nparts)
        .into_par_iter()
        .map(|part| {
            let mut dw = vec![T::ZERO; wsize];
            let mut col = Vec::<T>::new();
            for it in (part * items / nparts)..((part + 1) * items / nparts) {
                let ti = it % ntiles;
                let gi = (it / ntiles) % g.groups;
                let n = it / ntiles / g.groups;
                let t = Tile {
                    r0: ti * rpt,
                    r1: ((ti + 1) * rpt).min(rows),
                };
                let pt = t.cols(ow);
                col.resize(kc * pt, T::ZERO);
                let xs = &x[(n * g.cin + gi * cin_g) * isz..][..cin_g * isz];
                im2col(g, xs, cin_g, t, &mut col);
                // SAFETY: all pointers stay within dw, dy and col for the given strides.
                unsafe {
                    gemm(
                        cout_g,
                        kc,
                        pt,
                        dw.as_mut_ptr().add(gi * cout_g * kc),
                        1,
                        kc as isize,
                        true,
                        dy.as_ptr()
                            .add((n * g.cout + gi * cout_g) * osz + t.r0 * ow),
                        1,
                        osz as isize,
                        col.as_ptr(),
                        pt as isize,
                        1,
                        T::ONE,
                        T::ONE,
                        false,
                        false,
                        false,
                        Parallelism::None,
                    );
                }
            }
            dw
        })
        .collect();
    let mut it = parts.into_iter();
    let mut dw = it.next().unwrap_or_else(|| vec![T::ZERO; wsize]);
    for p in it {
        for (a, b) in dw.iter_mut().zip(&p) {
            *a += *b;
        }
    }
    dw
}

/// Bias gradient: `db[c] = sum over n and space of dy[n, c, ..]`.
pub fn bias_grad<T: Elem>(n: usize, c: usize, sp: usize, dy: &[T]) -> Vec<T> {
    (0..c)
        .into_par_iter()
        .map(|ch| {
            let mut acc = T::ZERO;
            for b in 0..n {
                // Several partial sums shorten the dependency chain and let it vectorise.
                let mut part = [T::ZERO; 8];
                let row = &dy[(b * c + ch) * sp..][..sp];
                let mut chunks = row.chunks_exact(8);
                for ch8 in &mut chunks {
                    for (p, v) in part.iter_mut().zip(ch8) {
                        *p += *v;
                    }
                }
                for v in chunks.remainder() {
                    acc += *v;
                }
                for p in part {
                    acc += p;
                }
            }
            acc
        })
        .collect()
}

/// Splits `items` into a fixed number of contiguous parts, runs `f` on each with its own
/// accumulator of `len` zeros and sums the accumulators in part order (deterministic).
fn sum_parts<T: Elem>(
    items: usize,
    len: usize,
    f: impl Fn(std::ops::Range<usize>, &mut [T]) + Sync,
) -> Vec<T> {
    let nparts = items.min(4 * num_threads()).max(1);
    let parts: Vec<Vec<T>> = (0..nparts)
        .into_par_iter()
        .map(|part| {
            let mut acc = vec![T::ZERO; len];
            f(
                (part * items / nparts)..((part + 1) * items / nparts),
                &mut acc,
            );
            acc
        })
        .collect();
    let mut it = parts.into_iter();
    let mut acc = it.next().unwrap_or_else(|| vec![T::ZERO; len]);
    for p in it {
        for (a, b) in acc.iter_mut().zip(&p) {
            *a += *b;
        }
    }
    acc
}

/// [`conv_fwd`] of f32 data written into `y` (`n * cout * osz` values, every one overwritten):
/// a caller that owns the output buffer (the runner's onnxruntime operator) saves the copy, and
/// stride-1 convolutions pad per work item rather than the whole input (`slab`).
/// The loop runs on `par` (without a register-blocked kernel, on rayon's pool); `leaky` applies
/// a leaky ReLU of that slope to the output (0: ReLU), fused into the loop.
pub fn conv_fwd_f32_into(
    g: &Geom,
    x: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    y: &mut [f32],
    par: &dyn Parallel,
    leaky: Option<f32>,
) {
    assert_eq!(y.len(), g.n * g.cout * g.osz(), "output buffer size");
    if micro::enabled() && g.s == [1; 3] {
        conv_fwd_slabs(g, (x, w, b), y, par, leaky);
    } else if micro::enabled() {
        conv_fwd_implicit_on(g, x, w, b, y, par, leaky);
    } else {
        y.copy_from_slice(&conv_fwd(g, x, w, b));
        if let Some(alpha) = leaky {
            leaky_relu(y, alpha);
        }
    }
}

/// Register-blocked weight gradient: `dw^T[kcol, co] += x_tap[kcol, p] * dy^T[p, co]`, one output row
/// at a time, with tap rows read in place from the phase-split padded input; the `dy` rows
/// are transposed (cheap: `cout_g` values per pixel against `kc * cout_g` multiply-adds).
/// Transposed back to `[co][kcol]` at the end.
fn conv_bwd_weight_f32(g: &Geom, x: &[f32], dy: &[f32]) -> Vec<f32> {
    let (osz, kc) = (g.osz(), g.kc());
    let (cout_g, ow) = (g.cout_g(), g.o[2]);
    let rows = g.rows();
    let xp = Padded::new(g, x);
    let offs = xp.tap_offsets(g);
    let rpt = rows_per_item(g, num_threads());
    let ntiles = rows.div_ceil(rpt);
    let items = g.n * g.groups * ntiles;
    let dwt = sum_parts::<f32>(items, g.groups * kc * cout_g, |range, acc| {
        let mut dyt: Vec<f32> = Vec::new();
        for it in range {
            let ti = it % ntiles;
            let gi = (it / ntiles) % g.groups;
            let n = it / ntiles / g.groups;
            let t = Tile {
                r0: ti * rpt,
                r1: ((ti + 1) * rpt).min(rows),
            };
            let pt = t.cols(ow);
            dyt.resize(pt * cout_g, 0.0);
            let dys = &dy[(n * g.cout + gi * cout_g) * osz + t.r0 * ow..];
            for co in 0..cout_g {
                for (p, &v) in dys[co * osz..][..pt].iter().enumerate() {
                    dyt[p * cout_g + co] = v;
                }
            }
            let c = Mat {
                ptr: acc[gi * kc * cout_g..].as_mut_ptr(),
                ld: cout_g,
            };
            for r in t.r0..t.r1 {
                let src = xp.data[xp.row_base(g, n, gi, r)..].as_ptr();
                let b = dyt[(r - t.r0) * ow * cout_g..].as_ptr();
                // SAFETY: fast path enabled; tap rows of ow values lie inside the padded input,
                // dyt holds ow x cout_g for this row, acc holds kc x cout_g.
                unsafe { micro::gemm_at(kc, ow, src, &offs, b, cout_g, &c, cout_g, true) };
            }
        }
    });
    let mut dw = vec![0.0f32; g.cout * kc];
    for gi in 0..g.groups {
        for k in 0..kc {
            for co in 0..cout_g {
                dw[(gi * cout_g + co) * kc + k] = dwt[(gi * kc + k) * cout_g + co];
            }
        }
    }
    dw
}
