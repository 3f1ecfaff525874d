//! The AVX-512 BF16 kernel (docs/DESIGN.md §8, reduced precision): the same register blocks as
//! the f32 AVX-512 kernel, but each step of k is a pair of taps held as two bf16 values in one
//! 32-bit lane, multiplied and summed into f32 accumulators by `vdpbf16ps`. That instruction
//! issues at the f32 FMA's rate and does twice its multiply-adds.

use super::avx512::{lane_masks, store_rows};
use super::pack::{Mat, Store};
use std::arch::x86_64::*;

/// `C[0..rows, 0..cols] (+)= A * B` over `pairs` tap pairs: A packed as `[block][pair][mr]`
/// bf16 pairs, B row `k` (16 pairs per vector, one per column) at `b + offs[k]`.
///
/// # Safety
/// The CPU has AVX-512 F, BW and BF16; `b + offs[k] + n` is readable for every `k < pairs`,
/// `n < cols`; `c` is writable for `rows` rows of `cols` at its stride.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
pub(crate) unsafe fn gemm(
    (pa, mr, nv): (&[u32], usize, usize),
    rows: usize,
    pairs: usize,
    b: *const u32,
    offs: &[usize],
    c: &Mat,
    cols: usize,
    st: Store<'_>,
) {
    match (mr, nv) {
        (8, 3) => gemm_v::<8, 3>(pa, rows, pairs, b, offs, c, cols, st),
        (6, 4) => gemm_v::<6, 4>(pa, rows, pairs, b, offs, c, cols, st),
        (12, 2) => gemm_v::<12, 2>(pa, rows, pairs, b, offs, c, cols, st),
        s => unreachable!("no bf16 kernel for block shape {s:?}"),
    }
}

#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn gemm_v<const M: usize, const V: usize>(
    pa: &[u32],
    rows: usize,
    pairs: usize,
    b: *const u32,
    offs: &[usize],
    c: &Mat,
    cols: usize,
    st: Store<'_>,
) {
    let mut n0 = 0;
    while n0 < cols {
        let masks = lane_masks::<V>(cols - n0);
        for (bi, blk) in pa.chunks(pairs * M).enumerate() {
            let mr = M.min(rows - bi * M);
            let cp = c.ptr.add(bi * M * c.ld + n0);
            let st = st.rows_from(bi * M);
            block::<M, V>(
                blk.as_ptr(),
                pairs,
                (b.add(n0), offs),
                cp,
                c.ld,
                mr,
                masks,
                st,
            );
        }
        n0 += 16 * V;
    }
}

/// One `M x 16V` block over every tap pair; masked loads keep reads of B inside its rows.
#[allow(clippy::too_many_arguments)]
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn block<const M: usize, const V: usize>(
    a: *const u32,
    pairs: usize,
    (b, offs): (*const u32, &[usize]),
    c: *mut f32,
    ldc: usize,
    mr: usize,
    mk: [__mmask16; V],
    st: Store<'_>,
) {
    let z = _mm512_setzero_ps();
    let zb: __m512bh = std::mem::transmute(_mm512_setzero_si512());
    let mut acc = [[z; V]; M];
    if let Some(bias) = st.bias {
        // a fixed trip count keeps the accumulators in registers (a loop of `mr` rows made
        // LLVM keep the whole block in memory: 4x slower)
        for (i, row) in acc.iter_mut().enumerate() {
            *row = [_mm512_set1_ps(if i < mr { bias[i] } else { 0.0 }); V];
        }
    }
    let mut ap = a;
    for &o in &offs[..pairs] {
        let bp = b.add(o);
        let mut bv = [zb; V];
        for (j, v) in bv.iter_mut().enumerate() {
            let raw = _mm512_maskz_loadu_epi32(mk[j], bp.add(16 * j) as *const i32);
            *v = std::mem::transmute::<__m512i, __m512bh>(raw);
        }
        for (i, row) in acc.iter_mut().enumerate() {
            let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(*ap.add(i) as i32));
            for (r, v) in row.iter_mut().zip(&bv) {
                *r = _mm512_dpbf16_ps(*r, av, *v);
            }
        }
        ap = ap.add(M);
    }
    store_rows(&acc, c, ldc, mr, mk, st);
}

/// Converts `lo[x]`, `hi[x]` (x < n) to bf16 pairs in `dst[x]` (`lo` in the low half), rounding
/// to nearest even as `crate::bf16::to_bf16` does; `hi` absent is zero.
///
/// # Safety
/// The CPU has AVX-512 F, BW and BF16; `lo`, `hi` readable and `dst` writable for `n` values.
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
pub(crate) unsafe fn interleave(lo: *const f32, hi: Option<*const f32>, dst: *mut u32, n: usize) {
    // Output lane 2i takes bf16 lane i (from `lo`), lane 2i + 1 takes lane 16 + i (from `hi`).
    let idx = _mm512_set_epi16(
        31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21, 5, 20, 4,
        19, 3, 18, 2, 17, 1, 16, 0,
    );
    let mut x = 0;
    while x < n {
        let m = lane_masks::<1>(n - x)[0];
        let l = _mm512_maskz_loadu_ps(m, lo.add(x));
        let h = match hi {
            Some(p) => _mm512_maskz_loadu_ps(m, p.add(x)),
            None => _mm512_setzero_ps(),
        };
        let both: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(h, l));
        let v = _mm512_permutexvar_epi16(idx, both);
        _mm512_mask_storeu_epi32(dst.add(x) as *mut i32, m, v);
        x += 16;
    }
}
