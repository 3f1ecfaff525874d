//! Entry points: run the kernel of the instruction set the operands were packed for.

use super::isa::Isa;
use super::pack::{BLayout, Mat, Packed, Store};

/// `C[0..rows, 0..cols] (+)= A * B` with A from `pack_a` (`depth` = k), stored as `st` says.
///
/// # Safety
/// A kernel must be enabled; `b` must be readable for `depth` rows of `cols` elements and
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
    st: Store<'_>,
) {
    #[cfg(target_arch = "x86_64")]
    match pa.isa {
        Isa::Avx512 => super::avx512::gemm(pa, rows, depth, b, bl, c, cols, st),
        Isa::Avx2 => super::avx2::gemm(pa, rows, depth, b, bl, c, cols, st),
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (pa, rows, depth, b, bl, c, cols, st);
        unreachable!("no register-blocked kernel on a non-x86 target")
    }
}

/// `C[0..rows, 0..cols] (+)= A * B` with A read in place (row m is `a + a_off[m]`, contiguous
/// along k) and B row-major with stride `ldb`. Used for the weight gradient, where A is the
/// tap rows of the padded input (rows = kernel taps, k = pixels) and B the transposed `dy`
/// tile: the pixel loop is the deep one, and both operands stream along it.
///
/// # Safety
/// A kernel must be enabled; `a`, `b` must be readable and `c` writable for the given shapes.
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
    match super::isa::isa() {
        Some(Isa::Avx512) => {
            super::avx512::gemm_at(rows, depth, a, a_off, b, ldb, c, cols, accumulate)
        }
        Some(Isa::Avx2) => super::avx2::gemm_at(rows, depth, a, a_off, b, ldb, c, cols, accumulate),
        None => unreachable!("gemm_at without an enabled kernel"),
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (rows, depth, a, a_off, b, ldb, c, cols, accumulate);
        unreachable!("no register-blocked kernel on a non-x86 target")
    }
}

/// `C[0..rows, 0..cols] (+)= A * B` on the AVX-512 BF16 kernel: A packed as bf16 tap pairs in
/// blocks of `mr` rows for `nv` vectors, B row k (bf16 pairs) at `b + offs[k]`, one per pair;
/// stored as `st` says.
///
/// # Safety
/// `crate::bf16::bf16_kernel()` holds; B rows are readable for `cols` pairs, `c` writable.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm_bf16(
    pa: (&[u32], usize, usize),
    rows: usize,
    b: *const u32,
    offs: &[usize],
    c: &Mat,
    cols: usize,
    st: Store<'_>,
) {
    #[cfg(target_arch = "x86_64")]
    super::avx512bf::gemm(pa, rows, offs.len(), b, offs, c, cols, st);
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (pa, rows, b, offs, c, cols, st);
        unreachable!("no bf16 kernel on a non-x86 target")
    }
}

/// `dst[x]` = the bf16 pair (`lo[x]`, `hi[x]` or 0), x < n, rounded to nearest even.
///
/// # Safety
/// `crate::bf16::bf16_kernel()` holds; the pointers are valid for `n` values.
pub(crate) unsafe fn interleave_bf16(
    lo: *const f32,
    hi: Option<*const f32>,
    dst: *mut u32,
    n: usize,
) {
    #[cfg(target_arch = "x86_64")]
    super::avx512bf::interleave(lo, hi, dst, n);
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (lo, hi, dst, n);
        unreachable!("no bf16 kernel on a non-x86 target")
    }
}
