//! AVX-512 f32 GEMM for the shapes convolutions produce: few rows (output channels), long
//! rows of pixels. `C[m, n] (+)= A[m, k] * B[k, n]` with A packed in blocks of `mr` rows and B
//! read in place (row stride, or a table of row offsets for implicit GEMM), so neither `dy`
//! nor the padded input is copied into an im2col buffer. The gemm crate runs its AVX2 kernel
//! here (50-85 GFLOP/s per core at these shapes); these kernels keep a whole `mr x 16*nv`
//! output block (24 registers) for the full k loop. The block shape is picked per call to
//! waste the fewest lanes on short rows (e.g. 64-wide outputs) and odd channel counts.

use std::sync::atomic::{AtomicU8, Ordering};

static MODE: AtomicU8 = AtomicU8::new(0);

/// Whether the AVX-512 path runs: detected once, and off when `CBEM_KERNELS_NO_AVX512` is set
/// (so the portable path can be tested and compared on the same machine).
pub(crate) fn enabled() -> bool {
    match MODE.load(Ordering::Relaxed) {
        1 => true,
        2 => false,
        _ => {
            let on = detect() && std::env::var_os("CBEM_KERNELS_NO_AVX512").is_none();
            MODE.store(if on { 1 } else { 2 }, Ordering::Relaxed);
            on
        }
    }
}

#[cfg(target_arch = "x86_64")]
fn detect() -> bool {
    std::is_x86_feature_detected!("avx512f")
}

#[cfg(not(target_arch = "x86_64"))]
fn detect() -> bool {
    false
}

/// Register-block shapes `(rows, 16-lane vectors)`, all 24 accumulators.
const SHAPES: [(usize, usize); 3] = [(8, 3), (6, 4), (12, 2)];

/// A packed in blocks of `mr` rows, `[block][k][mr]`, for a kernel with `nv` vectors per row.
pub(crate) struct Packed {
    data: Vec<f32>,
    mr: usize,
    nv: usize,
}

/// The block shape that wastes the fewest multiply lanes for a `rows x cols` output.
fn pick_shape(rows: usize, cols: usize) -> (usize, usize) {
    let cost = |(mr, nv): (usize, usize)| {
        let nr = 16 * nv;
        (rows.div_ceil(mr) * mr) as f64 * (cols.div_ceil(nr) * nr) as f64
    };
    SHAPES.into_iter().fold(
        SHAPES[0],
        |best, s| if cost(s) < cost(best) { s } else { best },
    )
}

/// Packs `A[m, k] = a[m * rs + k * cs]` (m < rows, k < depth) for an output `cols` wide,
/// zero-filling the missing rows of the last block.
pub(crate) fn pack_a(
    a: &[f32],
    rows: usize,
    depth: usize,
    rs: usize,
    cs: usize,
    cols: usize,
) -> Packed {
    let (mr, nv) = pick_shape(rows, cols);
    let blocks = rows.div_ceil(mr);
    let mut data = vec![0.0f32; blocks * depth * mr];
    for (bi, blk) in data.chunks_mut(depth * mr).enumerate() {
        for (k, v) in blk.chunks_mut(mr).enumerate() {
            for (i, x) in v.iter_mut().enumerate() {
                let m = bi * mr + i;
                if m < rows {
                    *x = a[m * rs + k * cs];
                }
            }
        }
    }
    Packed { data, mr, nv }
}

/// Output matrix: pointer and row stride in elements.
pub(crate) struct Mat {
    pub ptr: *mut f32,
    pub ld: usize,
}

/// How B is laid out.
#[derive(Clone, Copy)]
pub(crate) enum BLayout<'a> {
    /// Row-major with this row stride.
    Rows(usize),
    /// Row k starts at `b + offs[k]` (implicit GEMM: rows are shifted views of the padded
    /// input, so no im2col buffer is built).
    Offsets(&'a [usize]),
}

/// `C[0..rows, 0..cols] (+)= A * B` with A from [`pack_a`] (`depth` = k).
///
/// # Safety
/// [`enabled`] must be true; `b` must be readable for `depth` rows of `cols` elements and
/// `c` writable for `rows` rows of `cols` elements at the given strides.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm_packed(
    pa: &Packed,
    rows: usize,
    depth: usize,
    b: *const f32,
    bl: BLayout<'_>,
    c: &Mat,
    cols: usize,
    accumulate: bool,
) {
    #[cfg(target_arch = "x86_64")]
    {
        avx512::gemm(pa, rows, depth, b, bl, c, cols, accumulate)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (pa, rows, depth, b, bl, c, cols, accumulate);
        unreachable!("AVX-512 kernel on a non-x86 target")
    }
}

/// Rows of C per block in [`gemm_at`].
pub(crate) const MR2: usize = 12;

/// `C[0..rows, 0..cols] (+)= A * B` with A read in place (row m is `a + a_off[m]`, contiguous
/// along k) and B row-major with stride `ldb`. Used for the weight gradient, where A is the plain
/// im2col buffer (rows = kernel taps, k = pixels) and B the transposed `dy` tile: the pixel
/// loop is the deep one, and both operands stream along it.
///
/// # Safety
/// [`enabled`] must be true; `a`, `b` must be readable and `c` writable for the given shapes.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm_at(
    rows: usize,
    depth: usize,
    a: *const f32,
    a_off: &[usize],
    b: *const f32,
    ldb: usize,
    c: &Mat,
    cols: usize,
    accumulate: bool,
) {
    #[cfg(target_arch = "x86_64")]
    {
        avx512::gemm_at(rows, depth, a, a_off, b, ldb, c, cols, accumulate)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (rows, depth, a, a_off, b, ldb, c, cols, accumulate);
        unreachable!("AVX-512 kernel on a non-x86 target")
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{BLayout, Mat, Packed, MR2};
    use std::arch::x86_64::*;

    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn gemm(
        pa: &Packed,
        rows: usize,
        depth: usize,
        b: *const f32,
        bl: BLayout<'_>,
        c: &Mat,
        cols: usize,
        accumulate: bool,
    ) {
        match (pa.mr, pa.nv) {
            (8, 3) => gemm_v::<8, 3>(&pa.data, rows, depth, b, bl, c, cols, accumulate),
            (6, 4) => gemm_v::<6, 4>(&pa.data, rows, depth, b, bl, c, cols, accumulate),
            (12, 2) => gemm_v::<12, 2>(&pa.data, rows, depth, b, bl, c, cols, accumulate),
            s => unreachable!("no kernel for block shape {s:?}"),
        }
    }

    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f")]
    unsafe fn gemm_v<const M: usize, const V: usize>(
        pa: &[f32],
        rows: usize,
        depth: usize,
        b: *const f32,
        bl: BLayout<'_>,
        c: &Mat,
        cols: usize,
        accumulate: bool,
    ) {
        let mut n0 = 0;
        while n0 < cols {
            let masks = lane_masks::<V>(cols - n0);
            for (bi, blk) in pa.chunks(depth * M).enumerate() {
                let mr = M.min(rows - bi * M);
                let cp = c.ptr.add(bi * M * c.ld + n0);
                let a = blk.as_ptr();
                match bl {
                    BLayout::Rows(ld) => block::<M, V, _>(
                        a,
                        depth,
                        Strided(b.add(n0), ld),
                        cp,
                        c.ld,
                        mr,
                        masks,
                        accumulate,
                    ),
                    BLayout::Offsets(o) => block::<M, V, _>(
                        a,
                        depth,
                        Offs(b.add(n0), o),
                        cp,
                        c.ld,
                        mr,
                        masks,
                        accumulate,
                    ),
                }
            }
            n0 += 16 * V;
        }
    }

    /// Where row k of B starts.
    trait BRows: Copy {
        unsafe fn row(self, k: usize) -> *const f32;
    }

    #[derive(Clone, Copy)]
    struct Strided(*const f32, usize);

    impl BRows for Strided {
        #[inline(always)]
        unsafe fn row(self, k: usize) -> *const f32 {
            self.0.add(k * self.1)
        }
    }

    #[derive(Clone, Copy)]
    struct Offs<'a>(*const f32, &'a [usize]);

    impl BRows for Offs<'_> {
        #[inline(always)]
        unsafe fn row(self, k: usize) -> *const f32 {
            self.0.add(*self.1.get_unchecked(k))
        }
    }

    /// One `M x 16V` block over the full depth; masked loads keep reads of B inside its rows.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn block<const M: usize, const V: usize, R: BRows>(
        a: *const f32,
        depth: usize,
        b: R,
        c: *mut f32,
        ldc: usize,
        mr: usize,
        mk: [__mmask16; V],
        accumulate: bool,
    ) {
        let z = _mm512_setzero_ps();
        let mut acc = [[z; V]; M];
        let mut ap = a;
        for k in 0..depth {
            let bp = b.row(k);
            let mut bv = [z; V];
            for (j, v) in bv.iter_mut().enumerate() {
                *v = _mm512_maskz_loadu_ps(mk[j], bp.add(16 * j));
            }
            for (i, row) in acc.iter_mut().enumerate() {
                let av = _mm512_set1_ps(*ap.add(i));
                for (r, v) in row.iter_mut().zip(&bv) {
                    *r = _mm512_fmadd_ps(av, *v, *r);
                }
            }
            ap = ap.add(M);
        }
        for (i, row) in acc.iter().enumerate().take(mr) {
            let cr = c.add(i * ldc);
            for (j, v) in row.iter().enumerate() {
                let p = cr.add(16 * j);
                let v = if accumulate {
                    _mm512_add_ps(*v, _mm512_maskz_loadu_ps(mk[j], p))
                } else {
                    *v
                };
                _mm512_mask_storeu_ps(p, mk[j], v);
            }
        }
    }

    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn gemm_at(
        rows: usize,
        depth: usize,
        a: *const f32,
        a_off: &[usize],
        b: *const f32,
        ldb: usize,
        c: &Mat,
        cols: usize,
        accumulate: bool,
    ) {
        if rows == 0 {
            return;
        }
        let mut n0 = 0;
        while n0 < cols {
            let mk = lane_masks::<2>(cols - n0);
            let mut m0 = 0;
            while m0 < rows {
                let mr = MR2.min(rows - m0);
                // Rows past the end repeat the last valid row: always readable, never stored.
                let mut rp = [a; MR2];
                for (i, r) in rp.iter_mut().enumerate() {
                    *r = a.add(a_off[(m0 + i).min(rows - 1)]);
                }
                let cp = c.ptr.add(m0 * c.ld + n0);
                block_at(&rp, depth, b.add(n0), ldb, cp, c.ld, mr, mk, accumulate);
                m0 += MR2;
            }
            n0 += 32;
        }
    }

    /// One 12x32 block over the full depth.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn block_at(
        rp: &[*const f32; MR2],
        depth: usize,
        b: *const f32,
        ldb: usize,
        c: *mut f32,
        ldc: usize,
        mr: usize,
        mk: [__mmask16; 2],
        accumulate: bool,
    ) {
        let z = _mm512_setzero_ps();
        let mut acc = [[z; 2]; MR2];
        let mut bp = b;
        for k in 0..depth {
            let b0 = _mm512_maskz_loadu_ps(mk[0], bp);
            let b1 = _mm512_maskz_loadu_ps(mk[1], bp.add(16));
            for (row, r) in acc.iter_mut().zip(rp) {
                let av = _mm512_set1_ps(*r.add(k));
                row[0] = _mm512_fmadd_ps(av, b0, row[0]);
                row[1] = _mm512_fmadd_ps(av, b1, row[1]);
            }
            bp = bp.add(ldb);
        }
        for (i, row) in acc.iter().enumerate().take(mr) {
            let cr = c.add(i * ldc);
            for (j, v) in row.iter().enumerate() {
                let p = cr.add(16 * j);
                let v = if accumulate {
                    _mm512_add_ps(*v, _mm512_maskz_loadu_ps(mk[j], p))
                } else {
                    *v
                };
                _mm512_mask_storeu_ps(p, mk[j], v);
            }
        }
    }

    fn lane_masks<const V: usize>(nc: usize) -> [__mmask16; V] {
        let mut m = [0 as __mmask16; V];
        for (j, x) in m.iter_mut().enumerate() {
            let l = nc.saturating_sub(16 * j).min(16);
            *x = if l == 16 {
                0xffff
            } else {
                ((1u32 << l) - 1) as u16
            };
        }
        m
    }
}
