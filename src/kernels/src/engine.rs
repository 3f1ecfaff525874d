//! Slice-level convolution kernels: packed im2col / col2im over tiles of output rows feeding
//! the `gemm` crate. Everything is expressed as a 3-D convolution on NCDHW data; 2-D callers
//! use a depth of 1.

use crate::micro::{self, BLayout, Mat};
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
pub(crate) fn conv_bwd_data<T: Elem>(g: &Geom, dy: &[T], w: &[T], b: Option<&[T]>) -> Vec<T> {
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

/// Zero-padded copy of the input in which every (image, channel, depth, row) line of the
/// padded width `wp` is split into `sw` phases (`col = phase + sw * q` is stored at
/// `phase * qlen + q`). Every kernel tap of every output pixel is then in bounds, and for any
/// W stride the tap row of consecutive output pixels is contiguous: the kernel reads it in place.
struct Padded {
    data: Vec<f32>,
    /// Padded depth and height.
    dp: usize,
    hp: usize,
    /// Length of one phase and of one split line (`sw * qlen`).
    qlen: usize,
    line: usize,
}

impl Padded {
    fn new(g: &Geom, x: &[f32]) -> Self {
        let [id, ih, iw] = g.i;
        let [pd, ph, pw] = g.p;
        let sw = g.s[2];
        let (dp, hp, wp) = (id + 2 * pd, ih + 2 * ph, iw + 2 * pw);
        let qlen = wp.div_ceil(sw);
        let line = sw * qlen;
        let vol = dp * hp * line;
        let mut data = vec![0.0f32; g.n * g.cin * vol];
        data.par_chunks_mut(vol).enumerate().for_each(|(nc, dst)| {
            let src = &x[nc * g.isz()..][..g.isz()];
            for z in 0..id {
                for y in 0..ih {
                    let d = &mut dst[((z + pd) * hp + y + ph) * line..][..line];
                    let s = &src[(z * ih + y) * iw..][..iw];
                    if sw == 1 {
                        d[pw..pw + iw].copy_from_slice(s);
                    } else {
                        // Phase by phase, without a division per element.
                        for (phase, dq) in d.chunks_mut(qlen).enumerate() {
                            // q with pw <= phase + sw*q < pw + iw
                            let lo = pw.saturating_sub(phase).div_ceil(sw);
                            let hi = (pw + iw).saturating_sub(phase).div_ceil(sw).min(qlen);
                            for q in lo..hi {
                                dq[q] = s[phase + sw * q - pw];
                            }
                        }
                    }
                }
            }
        });
        Self {
            data,
            dp,
            hp,
            qlen,
            line,
        }
    }

    fn vol(&self) -> usize {
        self.dp * self.hp * self.line
    }

    /// Offset of kernel row (c, kz, ky, kx) from the position of output pixel 0 of a row.
    fn tap_offsets(&self, g: &Geom) -> Vec<usize> {
        let [kd, kh, kw] = g.k;
        let sw = g.s[2];
        let mut offs = Vec::with_capacity(g.kc());
        for c in 0..g.cin_g() {
            for kz in 0..kd {
                for ky in 0..kh {
                    for kx in 0..kw {
                        let tap = (kx % sw) * self.qlen + kx / sw;
                        offs.push(c * self.vol() + (kz * self.hp + ky) * self.line + tap);
                    }
                }
            }
        }
        offs
    }

    /// Offset of output row `r` (a (depth, height) pair) of image `n`, group `gi`.
    fn row_base(&self, g: &Geom, n: usize, gi: usize, r: usize) -> usize {
        let (oz, oy) = (r / g.o[1], r % g.o[1]);
        (n * g.cin + gi * g.cin_g()) * self.vol()
            + (oz * g.s[0] * self.hp + oy * g.s[1]) * self.line
    }
}

/// Unit-stride data gradient as a forward convolution of `dy` with the flipped, transposed
/// kernel and padding `k - 1 - p`: it then runs on the implicit-GEMM kernel with no col2im.
fn data_as_forward(g: &Geom, dy: &[f32], w: &[f32], b: Option<&[f32]>) -> Vec<f32> {
    let (cin_g, cout_g, kvol) = (g.cin_g(), g.cout_g(), g.kvol());
    let [kd, kh, kw] = g.k;
    let gt = Geom {
        n: g.n,
        cin: g.cout,
        cout: g.cin,
        groups: g.groups,
        i: g.o,
        o: g.i,
        k: g.k,
        s: [1; 3],
        p: [0, 1, 2].map(|a| g.k[a] - 1 - g.p[a]),
    };
    let mut wt = vec![0.0f32; w.len()];
    for gi in 0..g.groups {
        for co in 0..cout_g {
            for ci in 0..cin_g {
                let src = &w[((gi * cout_g + co) * cin_g + ci) * kvol..][..kvol];
                let dst = &mut wt[((gi * cin_g + ci) * cout_g + co) * kvol..][..kvol];
                for z in 0..kd {
                    for y in 0..kh {
                        for x in 0..kw {
                            dst[(z * kh + y) * kw + x] =
                                src[((kd - 1 - z) * kh + kh - 1 - y) * kw + kw - 1 - x];
                        }
                    }
                }
            }
        }
    }
    conv_fwd_implicit(&gt, dy, &wt, b)
}

/// Output rows per work item: enough items to balance the threads, few enough to amortise.
fn rows_per_item(g: &Geom) -> usize {
    let total = g.n * g.groups * g.rows();
    (total / (16 * num_threads())).clamp(1, 8)
}

/// Forward convolution as an implicit GEMM: the register-blocked kernel reads
/// each tap row straight from the padded input, so no im2col buffer is written at all.
fn conv_fwd_implicit(g: &Geom, x: &[f32], w: &[f32], b: Option<&[f32]>) -> Vec<f32> {
    let (osz, kc, ow) = (g.osz(), g.kc(), g.o[2]);
    let cout_g = g.cout_g();
    let xp = Padded::new(g, x);
    let offs = xp.tap_offsets(g);
    let packs: Vec<micro::Packed> = (0..g.groups)
        .map(|gi| micro::pack_a(&w[gi * cout_g * kc..], cout_g, kc, kc, 1, ow))
        .collect();
    let mut y = vec![0.0f32; g.n * g.cout * osz];
    let rows = g.rows();
    let rpi = rows_per_item(g);
    let per = rows.div_ceil(rpi);
    let yp = SyncPtr(y.as_mut_ptr());
    (0..g.n * g.groups * per).into_par_iter().for_each(|it| {
        let (ng, ri) = (it / per, it % per);
        let (n, gi) = (ng / g.groups, ng % g.groups);
        let c0 = gi * cout_g;
        for r in ri * rpi..((ri + 1) * rpi).min(rows) {
            // SAFETY: item (n, gi, rows) alone writes these output rows; B reads stay inside
            // the padded input by construction.
            unsafe {
                let dst = yp.get().add((n * g.cout + c0) * osz + r * ow);
                if let Some(b) = b {
                    for co in 0..cout_g {
                        std::slice::from_raw_parts_mut(dst.add(co * osz), ow).fill(b[c0 + co]);
                    }
                }
                let src = xp.data.as_ptr().add(xp.row_base(g, n, gi, r));
                let c = Mat { ptr: dst, ld: osz };
                micro::gemm_packed(
                    &packs[gi],
                    cout_g,
                    kc,
                    src,
                    BLayout::Offsets(&offs),
                    &c,
                    ow,
                    b.is_some(),
                );
            }
        }
    });
    y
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
    let rpt = rows_per_item(g);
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
