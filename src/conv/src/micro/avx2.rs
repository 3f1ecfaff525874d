//! The AVX2 + FMA kernels: 8-lane vectors and 16 registers, so blocks keep 12 accumulators
//! (the rest hold the B vectors and the broadcast A value). Full-width column blocks use plain
//! loads; only the last, partial block of a row pays for masked loads and stores.

use super::pack::{BLayout, BRows, Mat, Offs, Packed, Store, Strided};
use std::arch::x86_64::*;

/// Rows of C per block in [`gemm_at`] (6 x 2 vectors = 12 accumulators).
const MR2: usize = 6;

/// [`super::dispatch::gemm_packed`] for operands packed with AVX2 shapes.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn gemm(
    pa: &Packed,
    rows: usize,
    depth: usize,
    b: *const f32,
    bl: BLayout<'_>,
    c: &Mat,
    cols: usize,
    st: Store<'_>,
) {
    match (pa.mr, pa.nv) {
        (6, 2) => gemm_v::<6, 2>(&pa.data, rows, depth, b, bl, c, cols, st),
        (4, 3) => gemm_v::<4, 3>(&pa.data, rows, depth, b, bl, c, cols, st),
        (12, 1) => gemm_v::<12, 1>(&pa.data, rows, depth, b, bl, c, cols, st),
        s => unreachable!("no kernel for block shape {s:?}"),
    }
}

#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
unsafe fn gemm_v<const M: usize, const V: usize>(
    pa: &[f32],
    rows: usize,
    depth: usize,
    b: *const f32,
    bl: BLayout<'_>,
    c: &Mat,
    cols: usize,
    st: Store<'_>,
) {
    let mut n0 = 0;
    while n0 < cols {
        let left = cols - n0;
        let mk = lane_masks::<V>(left);
        for (bi, blk) in pa.chunks(depth * M).enumerate() {
            let mr = M.min(rows - bi * M);
            let cp = c.ptr.add(bi * M * c.ld + n0);
            let a = blk.as_ptr();
            let st = st.rows_from(bi * M);
            let full = left >= 8 * V;
            match (bl, full) {
                (BLayout::Rows(ld), true) => {
                    let br = Strided(b.add(n0), ld);
                    block::<M, V, false, _>(a, depth, br, cp, c.ld, mr, mk, st)
                }
                (BLayout::Rows(ld), false) => {
                    let br = Strided(b.add(n0), ld);
                    block::<M, V, true, _>(a, depth, br, cp, c.ld, mr, mk, st)
                }
                (BLayout::Offsets(o), true) => {
                    let br = Offs(b.add(n0), o);
                    block::<M, V, false, _>(a, depth, br, cp, c.ld, mr, mk, st)
                }
                (BLayout::Offsets(o), false) => {
                    let br = Offs(b.add(n0), o);
                    block::<M, V, true, _>(a, depth, br, cp, c.ld, mr, mk, st)
                }
            }
        }
        n0 += 8 * V;
    }
}

/// Loads 8 lanes at `p`, only the lanes of `mk` when `MASKED`.
#[inline(always)]
unsafe fn load<const MASKED: bool>(p: *const f32, mk: __m256i) -> __m256 {
    if MASKED {
        _mm256_maskload_ps(p, mk)
    } else {
        _mm256_loadu_ps(p)
    }
}

/// Stores `v` at `p`, only the lanes of `mk` when `MASKED`, added to what is there when
/// `st.accumulate`.
#[inline(always)]
unsafe fn store<const MASKED: bool>(p: *mut f32, mk: __m256i, v: __m256, st: Store<'_>) {
    let v = if st.accumulate {
        _mm256_add_ps(v, load::<MASKED>(p, mk))
    } else {
        v
    };
    if MASKED {
        _mm256_maskstore_ps(p, mk, v)
    } else {
        _mm256_storeu_ps(p, v)
    }
}

/// Stores the first `mr` rows of an accumulator block at `c` (row stride `ldc`), as [`store`].
#[inline(always)]
unsafe fn store_rows<const V: usize, const MASKED: bool>(
    acc: &[[__m256; V]],
    c: *mut f32,
    ldc: usize,
    mr: usize,
    mk: [__m256i; V],
    st: Store<'_>,
) {
    for (i, row) in acc.iter().enumerate().take(mr) {
        let cr = c.add(i * ldc);
        for (j, v) in row.iter().enumerate() {
            store::<MASKED>(cr.add(8 * j), mk[j], *v, st);
        }
    }
    if let Some(alpha) = st.leaky {
        leaky_rows::<MASKED>(c, ldc, mr, &mk, alpha);
    }
}

/// The leaky ReLU of slope `alpha` in [0, 1] over a block just stored (still in L1):
/// max(v, alpha v) is v * alpha exactly where v < 0. A pass of its own so that the k loop keeps
/// its registers (as in the AVX-512 kernel, where folding it into the store spilled them).
#[inline(never)]
#[target_feature(enable = "avx2,fma")]
unsafe fn leaky_rows<const MASKED: bool>(
    c: *mut f32,
    ldc: usize,
    mr: usize,
    mk: &[__m256i],
    alpha: f32,
) {
    let a = _mm256_set1_ps(alpha);
    for i in 0..mr {
        let cr = c.add(i * ldc);
        for (j, &m) in mk.iter().enumerate() {
            let p = cr.add(8 * j);
            let v = load::<MASKED>(p, m);
            let v = _mm256_max_ps(v, _mm256_mul_ps(v, a));
            if MASKED {
                _mm256_maskstore_ps(p, m, v)
            } else {
                _mm256_storeu_ps(p, v)
            }
        }
    }
}

/// One `M x 8V` block over the full depth; with `MASKED`, loads of B stay inside its rows.
#[allow(clippy::too_many_arguments)]
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn block<const M: usize, const V: usize, const MASKED: bool, R: BRows>(
    a: *const f32,
    depth: usize,
    b: R,
    c: *mut f32,
    ldc: usize,
    mr: usize,
    mk: [__m256i; V],
    st: Store<'_>,
) {
    let z = _mm256_setzero_ps();
    let mut acc = [[z; V]; M];
    if let Some(bias) = st.bias {
        // a fixed trip count keeps the accumulators in registers (a loop of `mr` rows made
        // LLVM keep the whole block in memory: 4x slower)
        for (i, row) in acc.iter_mut().enumerate() {
            *row = [_mm256_set1_ps(if i < mr { bias[i] } else { 0.0 }); V];
        }
    }
    let mut ap = a;
    for k in 0..depth {
        let bp = b.row(k);
        let mut bv = [z; V];
        for (j, v) in bv.iter_mut().enumerate() {
            *v = load::<MASKED>(bp.add(8 * j), mk[j]);
        }
        for (i, row) in acc.iter_mut().enumerate() {
            let av = _mm256_broadcast_ss(&*ap.add(i));
            for (r, v) in row.iter_mut().zip(&bv) {
                *r = _mm256_fmadd_ps(av, *v, *r);
            }
        }
        ap = ap.add(M);
    }
    store_rows::<V, MASKED>(&acc, c, ldc, mr, mk, st);
}

/// [`super::dispatch::gemm_at`] on AVX2.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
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
        let left = cols - n0;
        let mk = lane_masks::<2>(left);
        let mut m0 = 0;
        while m0 < rows {
            let mr = MR2.min(rows - m0);
            // Rows past the end repeat the last valid row: always readable, never stored.
            let mut rp = [a; MR2];
            for (i, r) in rp.iter_mut().enumerate() {
                *r = a.add(a_off[(m0 + i).min(rows - 1)]);
            }
            let cp = c.ptr.add(m0 * c.ld + n0);
            if left >= 16 {
                block_at::<false>(&rp, depth, b.add(n0), ldb, cp, c.ld, mr, mk, accumulate);
            } else {
                block_at::<true>(&rp, depth, b.add(n0), ldb, cp, c.ld, mr, mk, accumulate);
            }
            m0 += MR2;
        }
        n0 += 16;
    }
}

/// One 6x16 block over the full depth.
#[allow(clippy::too_many_arguments)]
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn block_at<const MASKED: bool>(
    rp: &[*const f32; MR2],
    depth: usize,
    b: *const f32,
    ldb: usize,
    c: *mut f32,
    ldc: usize,
    mr: usize,
    mk: [__m256i; 2],
    accumulate: bool,
) {
    let z = _mm256_setzero_ps();
    let mut acc = [[z; 2]; MR2];
    let mut bp = b;
    for k in 0..depth {
        let b0 = load::<MASKED>(bp, mk[0]);
        let b1 = load::<MASKED>(bp.add(8), mk[1]);
        for (row, r) in acc.iter_mut().zip(rp) {
            let av = _mm256_broadcast_ss(&*r.add(k));
            row[0] = _mm256_fmadd_ps(av, b0, row[0]);
            row[1] = _mm256_fmadd_ps(av, b1, row[1]);
        }
        bp = bp.add(ldb);
    }
    let st = Store {
        accumulate,
        ..Store::default()
    };
    store_rows::<2, MASKED>(&acc, c, ldc, mr, mk, st);
}

/// Lane masks (all bits set = active) for the first `nc` columns of `V` vectors.
#[target_feature(enable = "avx2")]
unsafe fn lane_masks<const V: usize>(nc: usize) -> [__m256i; V] {
    let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let mut m = [_mm256_setzero_si256(); V];
    for (j, x) in m.iter_mut().enumerate() {
        let l = nc.saturating_sub(8 * j).min(8) as i32;
        *x = _mm256_cmpgt_epi32(_mm256_set1_epi32(l), lane);
    }
    m
}
