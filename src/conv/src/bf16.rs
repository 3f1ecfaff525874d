//! The stride-1 forward convolution with bf16 operands and f32 sums (docs/DESIGN.md §8,
//! reduced precision): the slab path of [`crate::slab`] with each slab holding channel pairs
//! as bf16 pairs, so that the AVX-512 BF16 kernel multiplies two taps per instruction. Inputs
//! and weights are rounded to bf16 (8 significant bits); products of two bf16 values are exact
//! in f32, so the only other change from the f32 path is the summation order.

use crate::geom::{Geom, Parallel, SyncPtr};
use crate::micro::{self, Mat, Store};
use crate::slab::Slab;

/// 32-bit slab entries (bf16 pairs) a slab is sized for: about 1 MB, as the f32 slabs.
const SLAB_PAIRS: usize = 256 << 10;

/// `x` rounded to bf16 (nearest, ties to even), as the kernel's conversion does: subnormal
/// inputs become a zero of their sign and a NaN stays a (quiet) NaN.
pub fn to_bf16(x: f32) -> u16 {
    let b = x.to_bits();
    if x.is_nan() {
        return ((b >> 16) as u16) | 0x0040;
    }
    if b & 0x7f80_0000 == 0 {
        return ((b >> 16) & 0x8000) as u16;
    }
    ((b + 0x7fff + ((b >> 16) & 1)) >> 16) as u16
}

/// The f32 value of a bf16.
pub fn from_bf16(h: u16) -> f32 {
    f32::from_bits(u32::from(h) << 16)
}

/// Whether this process can run [`conv_fwd_bf16_into`]: the AVX-512 kernel is the one chosen
/// (no `CBEM_KERNELS_*` cap) and the CPU has AVX-512 BW and BF16.
pub fn bf16_kernel() -> bool {
    micro::wide() && has_bf16()
}

#[cfg(target_arch = "x86_64")]
fn has_bf16() -> bool {
    std::is_x86_feature_detected!("avx512bw") && std::is_x86_feature_detected!("avx512bf16")
}

#[cfg(not(target_arch = "x86_64"))]
fn has_bf16() -> bool {
    false
}

/// The slab geometry in pairs of input channels (see [`Slab`]).
struct PairSlab {
    pairs: usize,
    s: Slab,
}

impl PairSlab {
    fn new(g: &Geom) -> Self {
        let pairs = g.cin_g().div_ceil(2);
        PairSlab {
            pairs,
            s: Slab::sized(g, pairs, SLAB_PAIRS),
        }
    }

    /// The zero-padded bf16 slab of image `n`, group `gi`, output depth `z`, rows from `y0`.
    ///
    /// # Safety
    /// [`bf16_kernel`] holds.
    unsafe fn fill(
        &self,
        g: &Geom,
        x: &[f32],
        (n, gi, z, y0): (usize, usize, usize, usize),
    ) -> Vec<u32> {
        let [id, ih, iw] = g.i;
        let [pd, ph, pw] = g.p;
        let [kd, kh, _] = g.k;
        let sl = &self.s;
        let mut s = vec![0u32; self.pairs * sl.chan];
        for c in 0..self.pairs {
            let ch = |ci: usize| (n * g.cin + gi * g.cin_g() + ci) * id;
            for kz in 0..kd {
                let Some(zi) = (z + kz).checked_sub(pd).filter(|&v| v < id) else {
                    continue;
                };
                for r in 0..sl.rows + kh - 1 {
                    let Some(yi) = (y0 + r).checked_sub(ph).filter(|&v| v < ih) else {
                        continue;
                    };
                    let row = |ci: usize| x[((ch(ci) + zi) * ih + yi) * iw..][..iw].as_ptr();
                    let hi = (2 * c + 1 < g.cin_g()).then(|| row(2 * c + 1));
                    let at = c * sl.chan + kz * sl.plane + r * sl.line + pw;
                    micro::interleave_bf16(row(2 * c), hi, s[at..at + iw].as_mut_ptr(), iw);
                }
            }
        }
        s
    }
}

/// One group's weights as bf16 pairs packed for the kernel: `[block][tap pair][mr]`.
fn pack_pairs(g: &Geom, w: &[f32], gi: usize, slab: &PairSlab) -> (Vec<u32>, usize, usize) {
    let (cout_g, cin_g, kvol) = (g.cout_g(), g.cin_g(), g.kvol());
    let (mr, nv) = micro::avx512_shape(cout_g, g.o[2]);
    let depth = slab.pairs * kvol;
    let mut data = vec![0u32; cout_g.div_ceil(mr) * depth * mr];
    let wv = |co: usize, ci: usize, t: usize| {
        if ci < cin_g {
            u32::from(to_bf16(w[((gi * cout_g + co) * cin_g + ci) * kvol + t]))
        } else {
            0
        }
    };
    for (bi, blk) in data.chunks_mut(depth * mr).enumerate() {
        for (k, v) in blk.chunks_mut(mr).enumerate() {
            let (c, t) = (k / kvol, k % kvol);
            for (i, e) in v.iter_mut().enumerate() {
                let co = bi * mr + i;
                if co < cout_g {
                    *e = wv(co, 2 * c, t) | (wv(co, 2 * c + 1, t) << 16);
                }
            }
        }
    }
    (data, mr, nv)
}

/// Stride-1 forward convolution with bf16 operands and f32 sums, written into `y` (`n x cout x
/// osz` values, every one overwritten), on `par`; `leaky` applies a leaky ReLU of that slope
/// (0: ReLU) to each output row. Panics if [`bf16_kernel`] is false or a stride is not 1: the
/// caller chooses this path.
pub fn conv_fwd_bf16_into(
    g: &Geom,
    x: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    y: &mut [f32],
    par: &dyn Parallel,
    leaky: Option<f32>,
) {
    assert!(
        bf16_kernel(),
        "conv_fwd_bf16_into without the AVX-512 BF16 kernel"
    );
    assert_eq!(g.s, [1; 3], "conv_fwd_bf16_into takes stride 1 only");
    assert_eq!(y.len(), g.n * g.cout * g.osz(), "output buffer size");
    assert_eq!(x.len(), g.n * g.cin * g.isz(), "input buffer size");
    assert_eq!(w.len(), g.cout * g.kc(), "weight buffer size");
    let [od, oh, ow] = g.o;
    let (osz, cout_g) = (g.osz(), g.cout_g());
    let slab = PairSlab::new(g);
    let offs = slab.s.tap_offsets(g, slab.pairs);
    let packs: Vec<_> = (0..g.groups)
        .map(|gi| pack_pairs(g, w, gi, &slab))
        .collect();
    let blocks = oh.div_ceil(slab.s.rows);
    let yp = SyncPtr(y.as_mut_ptr());
    par.for_each(g.n * g.groups * od * blocks, &|it| {
        let (yb, z) = (it % blocks, (it / blocks) % od);
        let (n, gi) = (it / blocks / od / g.groups, (it / blocks / od) % g.groups);
        let y0 = yb * slab.s.rows;
        // SAFETY: bf16_kernel() was asserted above.
        let s = unsafe { slab.fill(g, x, (n, gi, z, y0)) };
        let c0 = gi * cout_g;
        let (pa, mr, nv) = &packs[gi];
        for oy in y0..(y0 + slab.s.rows).min(oh) {
            // SAFETY: item (n, gi, z, yb) alone writes these output rows; every tap of the row
            // lies inside the slab by construction; the kernel's features were checked.
            unsafe {
                let dst = yp.get().add((n * g.cout + c0) * osz + (z * oh + oy) * ow);
                let c = Mat { ptr: dst, ld: osz };
                let src = s.as_ptr().add((oy - y0) * slab.s.line);
                let st = Store {
                    accumulate: false,
                    bias: b.map(|b| &b[c0..c0 + cout_g]),
                    leaky,
                };
                micro::gemm_bf16((pa, *mr, *nv), cout_g, src, &offs, &c, ow, st);
            }
        }
    });
}
