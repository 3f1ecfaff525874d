//! AVX-512 f32 GEMM for the shapes convolutions produce: few rows (output channels), long
//! rows of pixels. `C[m, n] (+)= A[m, k] * B[k, n]` with A packed in blocks of 8 rows and B read
//! in place with a row stride, so the data-gradient GEMM can stream `dy` without a copy.
//! The gemm crate reaches 50-85 GFLOP/s per core at these shapes here; this kernel keeps a
//! whole 8x48 output block in 24 registers for the full k loop.

use std::sync::atomic::{AtomicU8, Ordering};

/// Rows of A per packed block (broadcast operands).
pub(crate) const MR: usize = 8;
/// Columns of B per kernel call (three 16-lane vectors).
pub(crate) const NR: usize = 48;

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

/// Packs `A[m, k] = a[m * rs + k * cs]` (m < rows, k < depth) into blocks of [`MR`] rows,
/// `[block][k][MR]`, zero-filling the missing rows of the last block.
pub(crate) fn pack_a(a: &[f32], rows: usize, depth: usize, rs: usize, cs: usize) -> Vec<f32> {
    let blocks = rows.div_ceil(MR);
    let mut p = vec![0.0f32; blocks * depth * MR];
    for (bi, blk) in p.chunks_mut(depth * MR).enumerate() {
        for (k, v) in blk.chunks_mut(MR).enumerate() {
            for (i, x) in v.iter_mut().enumerate() {
                let m = bi * MR + i;
                if m < rows {
                    *x = a[m * rs + k * cs];
                }
            }
        }
    }
    p
}

/// Operand description for [`gemm_packed`].
pub(crate) struct Mat {
    pub ptr: *mut f32,
    /// Row stride in elements.
    pub ld: usize,
}

/// How B is laid out.
#[derive(Clone, Copy)]
pub(crate) enum BLayout {
    /// Row-major with this row stride.
    Rows(usize),
    /// Column panels of [`NR`], `[panel][k][NR]` (what `im2col_panels` writes): every block
    /// then streams B sequentially, which the prefetcher follows even for deep k.
    Panels,
}

/// `C[0..rows, 0..cols] (+)= A * B` with A from [`pack_a`] (`depth` = k) and B a row-strided
/// `depth x cols` matrix.
///
/// # Safety
/// [`enabled`] must be true; `b` must be readable for `depth` rows of `cols` elements and
/// `c` writable for `rows` rows of `cols` elements at the given strides.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm_packed(
    pa: &[f32],
    rows: usize,
    depth: usize,
    b: *const f32,
    bl: BLayout,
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

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{BLayout, Mat, MR, NR};
    use std::arch::x86_64::*;

    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn gemm(
        pa: &[f32],
        rows: usize,
        depth: usize,
        b: *const f32,
        bl: BLayout,
        c: &Mat,
        cols: usize,
        accumulate: bool,
    ) {
        let mut n0 = 0;
        while n0 < cols {
            let nc = NR.min(cols - n0);
            let masks = lane_masks(nc);
            let (bp, ldb) = match bl {
                BLayout::Rows(ld) => (b.add(n0), ld),
                BLayout::Panels => (b.add(n0 * depth), NR),
            };
            for (bi, blk) in pa.chunks(depth * MR).enumerate() {
                let mr = MR.min(rows - bi * MR);
                let cp = c.ptr.add(bi * MR * c.ld + n0);
                block(
                    blk.as_ptr(),
                    depth,
                    bp,
                    ldb,
                    cp,
                    c.ld,
                    mr,
                    masks,
                    accumulate,
                );
            }
            n0 += NR;
        }
    }

    fn lane_masks(nc: usize) -> [__mmask16; 3] {
        let m = |j: usize| -> __mmask16 {
            let l = nc.saturating_sub(16 * j).min(16);
            if l == 16 {
                0xffff
            } else {
                ((1u32 << l) - 1) as u16
            }
        };
        [m(0), m(1), m(2)]
    }

    /// One 8x48 block over the full depth; masked loads keep reads of B inside its rows.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn block(
        a: *const f32,
        depth: usize,
        b: *const f32,
        ldb: usize,
        c: *mut f32,
        ldc: usize,
        mr: usize,
        mk: [__mmask16; 3],
        accumulate: bool,
    ) {
        let z = _mm512_setzero_ps();
        let mut acc = [[z; 3]; MR];
        let mut ap = a;
        let mut bp = b;
        for _ in 0..depth {
            let b0 = _mm512_maskz_loadu_ps(mk[0], bp);
            let b1 = _mm512_maskz_loadu_ps(mk[1], bp.add(16));
            let b2 = _mm512_maskz_loadu_ps(mk[2], bp.add(32));
            for (i, row) in acc.iter_mut().enumerate() {
                let av = _mm512_set1_ps(*ap.add(i));
                row[0] = _mm512_fmadd_ps(av, b0, row[0]);
                row[1] = _mm512_fmadd_ps(av, b1, row[1]);
                row[2] = _mm512_fmadd_ps(av, b2, row[2]);
            }
            ap = ap.add(MR);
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
}
