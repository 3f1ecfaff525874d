//! Operand layouts shared by every kernel: A packed in row blocks, B rows in place, C.

use super::isa::Isa;

/// A packed in blocks of `mr` rows, `[block][k][mr]`, for a kernel with `nv` vectors per row.
pub(crate) struct Packed {
    pub(super) data: Vec<f32>,
    pub(super) mr: usize,
    pub(super) nv: usize,
    /// The instruction set whose block shapes these are.
    pub(super) isa: Isa,
}

/// The block shape of `isa` with the least expected time for a `rows x cols` output: the
/// multiply lanes it issues (wasted ones included), each at its shape's [`Isa::lane_cost`].
fn pick_shape(isa: Isa, rows: usize, cols: usize) -> (usize, usize) {
    let cost = |(mr, nv): (usize, usize)| {
        let nr = isa.lanes() * nv;
        let lanes = (rows.div_ceil(mr) * mr) as f64 * (cols.div_ceil(nr) * nr) as f64;
        lanes * isa.lane_cost((mr, nv))
    };
    let shapes = isa.shapes();
    shapes.iter().copied().fold(
        shapes[0],
        |best, s| if cost(s) < cost(best) { s } else { best },
    )
}

/// The AVX-512 block shape for a `rows x cols` output (the bf16 kernel's blocks are the f32
/// kernel's, a lane holding a pair of taps instead of one).
pub(crate) fn avx512_shape(rows: usize, cols: usize) -> (usize, usize) {
    pick_shape(Isa::Avx512, rows, cols)
}

/// Packs `A[m, k] = a[m * rs + k * cs]` (m < rows, k < depth) for an output `cols` wide,
/// zero-filling the missing rows of the last block. Only called when a kernel is enabled.
pub(crate) fn pack_a(
    a: &[f32],
    rows: usize,
    depth: usize,
    rs: usize,
    cs: usize,
    cols: usize,
) -> Packed {
    let isa = super::isa::isa().expect("pack_a is only called with a kernel enabled");
    let (mr, nv) = pick_shape(isa, rows, cols);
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
    Packed { data, mr, nv, isa }
}

/// What a kernel does with its sums as it stores a block of C: the convolution's epilogue,
/// applied while the block is in registers instead of in passes over the output afterwards
/// (those passes, a bias fill and a scalar activation loop, took 8 % of a scene's time).
#[derive(Clone, Copy, Default)]
pub(crate) struct Store<'a> {
    /// Add the sums to what C holds (else overwrite it).
    pub accumulate: bool,
    /// Start row m's sums at `bias[m]` (one value per row of C).
    pub bias: Option<&'a [f32]>,
    /// Apply a leaky ReLU of this slope in [0, 1] (0: ReLU) to what is stored.
    pub leaky: Option<f32>,
}

impl Store<'_> {
    /// The same epilogue for the rows of C from `m0` on.
    pub(super) fn rows_from(self, m0: usize) -> Self {
        Store {
            bias: self.bias.map(|b| &b[m0..]),
            ..self
        }
    }
}

/// Output matrix: pointer and row stride in elements.
pub(crate) struct Mat {
    /// First element.
    pub ptr: *mut f32,
    /// Row stride in elements.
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

/// Where row k of B starts.
pub(super) trait BRows: Copy {
    /// # Safety
    /// `k` must be a row of B.
    unsafe fn row(self, k: usize) -> *const f32;
}

/// B rows at a fixed stride.
#[derive(Clone, Copy)]
pub(super) struct Strided(pub *const f32, pub usize);

impl BRows for Strided {
    #[inline(always)]
    unsafe fn row(self, k: usize) -> *const f32 {
        self.0.add(k * self.1)
    }
}

/// B rows at tabulated offsets.
#[derive(Clone, Copy)]
pub(super) struct Offs<'a>(pub *const f32, pub &'a [usize]);

impl BRows for Offs<'_> {
    #[inline(always)]
    unsafe fn row(self, k: usize) -> *const f32 {
        self.0.add(*self.1.get_unchecked(k))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The runner's refinement-stage shapes on AVX2: 16 channels take (6, 2) blocks although
    /// they waste 2 of 18 rows (a (4, 3) lane costs 1.3), 8 channels keep (4, 3), which fits
    /// them exactly where (6, 2) would waste a third.
    #[test]
    fn avx2_picks_shapes_by_lane_cost() {
        assert_eq!(pick_shape(Isa::Avx2, 16, 256), (6, 2));
        assert_eq!(pick_shape(Isa::Avx2, 8, 512), (4, 3));
        assert_eq!(pick_shape(Isa::Avx512, 16, 256), (8, 3));
    }
}
