//! The AVX-512 kernels: 16-lane vectors, 24 accumulators per block, masked loads and stores
//! at row ends.

use super::pack::{BLayout, BRows, Mat, Offs, Packed, Store, Strided};
use std::arch::x86_64::*;

/// Rows of C per block in [`gemm_at`] (12 x 2 vectors = 24 accumulators).
const MR2: usize = 12;

/// [`super::dispatch::gemm_packed`] for operands packed with AVX-512 shapes.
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
    st: Store<'_>,
) {
    match (pa.mr, pa.nv) {
        (8, 3) => gemm_v::<8, 3>(&pa.data, rows, depth, b, bl, c, cols, st),
        (6, 4) => gemm_v::<6, 4>(&pa.data, rows, depth, b, bl, c, cols, st),
        (12, 2) => gemm_v::<12, 2>(&pa.data, rows, depth, b, bl, c, cols, st),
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
    st: Store<'_>,
) {
    let mut n0 = 0;
    while n0 < cols {
        let masks = lane_masks::<V>(cols - n0);
        for (bi, blk) in pa.chunks(depth * M).enumerate() {
            let mr = M.min(rows - bi * M);
            let cp = c.ptr.add(bi * M * c.ld + n0);
            let a = blk.as_ptr();
            let st = st.rows_from(bi * M);
            match bl {
                BLayout::Rows(ld) => {
                    block::<M, V, _>(a, depth, Strided(b.add(n0), ld), cp, c.ld, mr, masks, st)
                }
                BLayout::Offsets(o) => {
                    block::<M, V, _>(a, depth, Offs(b.add(n0), o), cp, c.ld, mr, masks, st)
                }
            }
        }
        n0 += 16 * V;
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
    st: Store<'_>,
) {
    let z = _mm512_setzero_ps();
    let mut acc = [[z; V]; M];
    if let Some(bias) = st.bias {
        // a fixed trip count keeps the accumulators in registers (a loop of `mr` rows made
        // LLVM keep the whole block in memory: 4x slower)
        for (i, row) in acc.iter_mut().enumerate() {
            *row = [_mm512_set1_ps(if i < mr { bias[i] } else { 0.0 }); V];
        }
    }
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
    store_rows(&acc, c, ldc, mr, mk, st);
}

/// [`super::dispatch::gemm_at`] on AVX-512.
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
    let st = Store {
        accumulate,
        ..Store::default()
    };
    store_rows(&acc, c, ldc, mr, mk, st);
}

/// Stores the first `mr` rows of an accumulator block at `c` (row stride `ldc`), only the
/// lanes of `mk`: added to what is there when `st.accumulate`, then through `st.leaky`'s
/// activation ([`leaky_rows`]).
#[inline]
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn store_rows<const V: usize>(
    acc: &[[__m512; V]],
    c: *mut f32,
    ldc: usize,
    mr: usize,
    mk: [__mmask16; V],
    st: Store<'_>,
) {
    for (i, row) in acc.iter().enumerate().take(mr) {
        let cr = c.add(i * ldc);
        for (j, v) in row.iter().enumerate() {
            let p = cr.add(16 * j);
            let v = if st.accumulate {
                _mm512_add_ps(*v, _mm512_maskz_loadu_ps(mk[j], p))
            } else {
                *v
            };
            _mm512_mask_storeu_ps(p, mk[j], v);
        }
    }
    if let Some(alpha) = st.leaky {
        leaky_rows(c, ldc, mr, &mk, alpha);
    }
}

/// The leaky ReLU of slope `alpha` in [0, 1] over a block just stored (still in L1):
/// max(v, alpha v) is v * alpha exactly where v < 0. A pass of its own, not a step of the
/// store: applied to the accumulators it cost the kernel registers, and the spills inside the k
/// loop made it 2-4x slower.
#[inline(never)]
#[target_feature(enable = "avx512f")]
unsafe fn leaky_rows(c: *mut f32, ldc: usize, mr: usize, mk: &[__mmask16], alpha: f32) {
    let a = _mm512_set1_ps(alpha);
    for i in 0..mr {
        let cr = c.add(i * ldc);
        for (j, &m) in mk.iter().enumerate() {
            let p = cr.add(16 * j);
            let v = _mm512_maskz_loadu_ps(m, p);
            _mm512_mask_storeu_ps(p, m, _mm512_max_ps(v, _mm512_mul_ps(v, a)));
        }
    }
}

pub(super) fn lane_masks<const V: usize>(nc: usize) -> [__mmask16; V] {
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
