//! Slice-level convolution kernels: packed im2col / col2im over tiles of output rows feeding
//! the `gemm` crate. Everything is expressed as a 3-D convolution on NCDHW data; 2-D callers
//! use a depth of 1.

use crate::micro::{self, BLayout, Mat, NR};
use gemm::{gemm, Parallelism};
use rayon::prelude::*;
use std::any::TypeId;
use std::sync::OnceLock;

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

/// Full geometry of one convolution, in forward-convolution terms: `i` is the input (x)
/// spatial size, `o` the output (y) size, weights are `[cout, cin / groups, k..]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Geom {
    pub n: usize,
    pub cin: usize,
    pub cout: usize,
    pub groups: usize,
    pub i: [usize; 3],
    pub o: [usize; 3],
    pub k: [usize; 3],
    pub s: [usize; 3],
    pub p: [usize; 3],
}

impl Geom {
    pub fn cin_g(&self) -> usize {
        self.cin / self.groups
    }
    pub fn cout_g(&self) -> usize {
        self.cout / self.groups
    }
    pub fn kvol(&self) -> usize {
        self.k.iter().product()
    }
    /// Columns of the per-group weight matrix (= rows of the im2col buffer).
    pub fn kc(&self) -> usize {
        self.cin_g() * self.kvol()
    }
    pub fn isz(&self) -> usize {
        self.i.iter().product()
    }
    pub fn osz(&self) -> usize {
        self.o.iter().product()
    }
    /// Output rows, i.e. (depth, height) pairs; tiles are ranges of these.
    fn rows(&self) -> usize {
        self.o[0] * self.o[1]
    }
    /// Rows per tile so that a `krows x tile` buffer stays near the L2-sized budget.
    fn rows_per_tile(&self, krows: usize, elem: usize) -> usize {
        let cols = tile_bytes() / (krows * elem).max(1);
        (cols / self.o[2].max(1)).clamp(1, self.rows().max(1))
    }
}

/// Tile budget in bytes. Overridable with `CBEM_KERNELS_TILE_KB` because the best value
/// depends on the cache sizes of the machine; the default fits a per-core L2 of 1-2 MB.
fn tile_bytes() -> usize {
    static V: OnceLock<usize> = OnceLock::new();
    *V.get_or_init(|| {
        std::env::var("CBEM_KERNELS_TILE_KB")
            .ok()
            .and_then(|s| s.parse::<usize>().ok())
            .filter(|&v| v > 0)
            .map_or(768 << 10, |kb| kb << 10)
    })
}

fn num_threads() -> usize {
    candle_core::utils::get_num_threads().max(1)
}

/// `s` as f32 when `T` is f32 and the AVX-512 kernel is available.
fn fast_f32<T: Elem>(s: &[T]) -> Option<&[f32]> {
    if TypeId::of::<T>() == TypeId::of::<f32>() && micro::enabled() {
        // SAFETY: T is f32.
        Some(unsafe { std::slice::from_raw_parts(s.as_ptr().cast::<f32>(), s.len()) })
    } else {
        None
    }
}

/// Raw pointer that rayon tasks may share; every task writes a disjoint region.
#[derive(Clone, Copy)]
struct SyncPtr<T>(*mut T);
unsafe impl<T> Send for SyncPtr<T> {}
unsafe impl<T> Sync for SyncPtr<T> {}
impl<T> SyncPtr<T> {
    // A method (not field access) so closures capture the whole Sync wrapper.
    fn get(self) -> *mut T {
        self.0
    }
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

/// [`im2col`] written as column panels `[panel][row][NR]` for the AVX-512 kernel (`col`
/// holds `ceil(cols / NR) * rows * NR` elements; the tail of the last panel is left as is
/// because the kernel masks it).
fn im2col_panels<T: Elem>(g: &Geom, x: &[T], nch: usize, t: Tile, col: &mut [T]) {
    let [id, ih, iw] = g.i;
    let [_, oh, ow] = g.o;
    let [kd, kh, kw] = g.k;
    let [sd, sh, sw] = g.s;
    let [pd, ph, pw] = g.p;
    let pt = t.cols(ow);
    let krows = nch * kd * kh * kw;
    let plane = ih * iw;
    let vol = id * plane;
    for (pb, panel) in col.chunks_mut(krows * NR).take(pt.div_ceil(NR)).enumerate() {
        let p0 = pb * NR;
        let p1 = (p0 + NR).min(pt);
        let mut rows = panel.chunks_mut(NR);
        for c in 0..nch {
            let xc = &x[c * vol..][..vol];
            for kz in 0..kd {
                for ky in 0..kh {
                    for kx in 0..kw {
                        let dst = rows.next().expect("panel rows");
                        let (lo, hi) = valid_range(ow, sw, kx, pw, iw);
                        let mut p = p0;
                        while p < p1 {
                            let r = t.r0 + p / ow;
                            let ox0 = p % ow;
                            let len = (ow - ox0).min(p1 - p);
                            let seg = &mut dst[p - p0..][..len];
                            p += len;
                            let (iz, iy) =
                                match (tap(r / oh, sd, kz, pd, id), tap(r % oh, sh, ky, ph, ih)) {
                                    (Some(a), Some(b)) => (a, b),
                                    _ => {
                                        seg.fill(T::ZERO);
                                        continue;
                                    }
                                };
                            let src = &xc[iz * plane + iy * iw..][..iw];
                            // Valid part of this segment, in segment coordinates.
                            let a = lo.clamp(ox0, ox0 + len) - ox0;
                            let b = hi.clamp(ox0, ox0 + len) - ox0;
                            seg[..a].fill(T::ZERO);
                            seg[b.max(a)..].fill(T::ZERO);
                            if a < b {
                                let s0 = (ox0 + a) * sw + kx - pw;
                                if sw == 1 {
                                    seg[a..b].copy_from_slice(&src[s0..s0 + b - a]);
                                } else {
                                    for (j, v) in seg[a..b].iter_mut().enumerate() {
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
pub(crate) fn conv_fwd<T: Elem>(g: &Geom, x: &[T], w: &[T], b: Option<&[T]>) -> Vec<T> {
    let (isz, osz, kc) = (g.isz(), g.osz(), g.kc());
    let (cin_g, cout_g, ow) = (g.cin_g(), g.cout_g(), g.o[2]);
    let mut y = vec![T::ZERO; g.n * g.cout * osz];
    let rows = g.rows();
    let rpt = g.rows_per_tile(kc, std::mem::size_of::<T>());
    let ntiles = rows.div_ceil(rpt);
    let items = g.n * g.groups * ntiles;
    let yp = SyncPtr(y.as_mut_ptr());
    let packs: Option<Vec<Vec<f32>>> = fast_f32(w).map(|wf| {
        (0..g.groups)
            .map(|gi| micro::pack_a(&wf[gi * cout_g * kc..], cout_g, kc, kc, 1))
            .collect()
    });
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
            if packs.is_some() {
                col.resize(kc * pt.div_ceil(NR) * NR, T::ZERO);
                im2col_panels(g, xs, cin_g, t, col);
            } else {
                col.resize(kc * pt, T::ZERO);
                im2col(g, xs, cin_g, t, col);
            }
            let c0 = gi * cout_g;
            // SAFETY: item (n, gi, ti) alone writes rows c0..c0+cout_g, columns of tile ti.
            unsafe {
                let dst = yp.get().add((n * g.cout + c0) * osz + t.r0 * ow);
                if let Some(b) = b {
                    for co in 0..cout_g {
                        std::slice::from_raw_parts_mut(dst.add(co * osz), pt).fill(b[c0 + co]);
                    }
                }
                if let Some(packs) = &packs {
                    let c = Mat {
                        ptr: dst.cast::<f32>(),
                        ld: osz,
                    };
                    let bp = col.as_ptr().cast::<f32>();
                    micro::gemm_packed(
                        &packs[gi],
                        cout_g,
                        kc,
                        bp,
                        BLayout::Panels,
                        &c,
                        pt,
                        b.is_some(),
                    );
                    return;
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
pub(crate) fn conv_bwd_data<T: Elem>(g: &Geom, dy: &[T], w: &[T], b: Option<&[T]>) -> Vec<T> {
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
            if let Some(b) = b {
                for (c, plane) in dxs.chunks_mut(isz).enumerate() {
                    plane.fill(b[ch0 + c]);
                }
            }
            let mrows = clen * kvol;
            let pack = fast_f32(w)
                .map(|wf| micro::pack_a(&wf[gi * cout_g * kc + c0 * kvol..], mrows, cout_g, 1, kc));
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
                            false,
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
pub(crate) fn conv_bwd_weight<T: Elem>(g: &Geom, x: &[T], dy: &[T]) -> Vec<T> {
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
pub(crate) fn bias_grad<T: Elem>(n: usize, c: usize, sp: usize, dy: &[T]) -> Vec<T> {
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

/// Channels-last copy of each (image, group): `[n][group][space][cin_g]`, so that one kernel
/// tap of one pixel is a contiguous run of `cin_g` values.
fn channels_last(g: &Geom, x: &[f32]) -> Vec<f32> {
    let (isz, cin_g) = (g.isz(), g.cin_g());
    let mut out = vec![0.0f32; x.len()];
    const SB: usize = 64;
    // Blocks of SB pixels keep the cin_g source lines of a block in L1.
    out.par_chunks_mut(cin_g * SB)
        .enumerate()
        .for_each(|(bi, dst)| {
            for (j, run) in dst.chunks_mut(cin_g).enumerate() {
                let flat = bi * SB + j; // (image, group) * isz + pixel
                let (ng, sp) = (flat / isz, flat % isz);
                let src = &x[ng * cin_g * isz + sp..];
                for (c, v) in run.iter_mut().enumerate() {
                    *v = src[c * isz];
                }
            }
        });
    out
}

/// AVX-512 weight gradient: `dw'[co][tap][ci] += dy_tile * colT`, where `colT` holds, per
/// pixel, all taps of the channels-last input as panels of `NR` columns; permuted back to
/// `[co][ci][tap]` at the end.
fn conv_bwd_weight_f32(g: &Geom, x: &[f32], dy: &[f32]) -> Vec<f32> {
    let (isz, osz, kc, kvol) = (g.isz(), g.osz(), g.kc(), g.kvol());
    let (cin_g, cout_g) = (g.cin_g(), g.cout_g());
    let [id, ih, iw] = g.i;
    let [_, oh, ow] = g.o;
    let [kd, kh, kw] = g.k;
    let [sd, sh, sw] = g.s;
    let [pd, ph, pw] = g.p;
    let xcl = channels_last(g, x);
    let rows = g.rows();
    let rpt = g.rows_per_tile(kc, 4);
    let ntiles = rows.div_ceil(rpt);
    let items = g.n * g.groups * ntiles;
    let nkb = kc.div_ceil(NR);
    let dwp = sum_parts::<f32>(items, g.cout * kc, |range, dw| {
        let mut colt: Vec<f32> = Vec::new();
        for it in range {
            let ti = it % ntiles;
            let gi = (it / ntiles) % g.groups;
            let n = it / ntiles / g.groups;
            let t = Tile {
                r0: ti * rpt,
                r1: ((ti + 1) * rpt).min(rows),
            };
            let pt = t.cols(ow);
            colt.resize(nkb * pt * NR, 0.0);
            let xg = &xcl[(n * g.groups + gi) * isz * cin_g..][..isz * cin_g];
            for p in 0..pt {
                let r = t.r0 + p / ow;
                let ox = p % ow;
                let (oz, oy) = (r / oh, r % oh);
                let mut k = 0;
                for kz in 0..kd {
                    let iz = tap(oz, sd, kz, pd, id);
                    for ky in 0..kh {
                        let iy = tap(oy, sh, ky, ph, ih);
                        for kx in 0..kw {
                            let ix = tap(ox, sw, kx, pw, iw);
                            let src = match (iz, iy, ix) {
                                (Some(a), Some(b), Some(c)) => {
                                    Some(&xg[((a * ih + b) * iw + c) * cin_g..][..cin_g])
                                }
                                _ => None,
                            };
                            let mut done = 0;
                            while done < cin_g {
                                let (kb, j) = ((k + done) / NR, (k + done) % NR);
                                let len = (NR - j).min(cin_g - done);
                                let d = &mut colt[(kb * pt + p) * NR + j..][..len];
                                match src {
                                    Some(s) => d.copy_from_slice(&s[done..done + len]),
                                    None => d.fill(0.0),
                                }
                                done += len;
                            }
                            k += cin_g;
                        }
                    }
                }
            }
            let pa = micro::pack_a(
                &dy[(n * g.cout + gi * cout_g) * osz + t.r0 * ow..],
                cout_g,
                pt,
                osz,
                1,
            );
            let c = Mat {
                ptr: dw[gi * cout_g * kc..].as_mut_ptr(),
                ld: kc,
            };
            // SAFETY: fast path enabled; colt holds nkb panels of pt x NR; dw holds cout_g x kc.
            unsafe {
                micro::gemm_packed(
                    &pa,
                    cout_g,
                    pt,
                    colt.as_ptr(),
                    BLayout::Panels,
                    &c,
                    kc,
                    true,
                )
            };
        }
    });
    // [co][tap][ci] -> [co][ci][tap]
    let mut dw = vec![0.0f32; dwp.len()];
    for co in 0..g.cout {
        for tp in 0..kvol {
            for ci in 0..cin_g {
                dw[(co * cin_g + ci) * kvol + tp] = dwp[(co * kvol + tp) * cin_g + ci];
            }
        }
    }
    dw
}
