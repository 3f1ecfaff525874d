//! The hourglasses' way up as the runner runs it (docs/DESIGN.md §8): a 3x3x3 transposed
//! convolution of stride 2, padding 1 and output padding 1 (every axis doubled) split into its
//! eight output phases. Along one axis an even output 2j reads input j through kernel tap 1, an
//! odd one 2j + 1 reads j through tap 2 and j + 1 through tap 0; so each phase is a stride-1
//! convolution with one or two taps per axis over the input padded by one zero plane at its
//! far end, which the register-blocked kernel multiplies in place. onnxruntime's ConvTranspose
//! reached about 25 GFLOP/s on these nodes.

use crate::geom::{Parallel, SyncPtr};
use crate::micro::{self, BLayout, Mat, Packed, Store};

/// The shape of one upsampling transposed convolution: weights `[cin, cout, 3, 3, 3]`, input
/// `[n, cin, d, h, w]`, output `[n, cout, 2d, 2h, 2w]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct UpGeom {
    /// Batch size.
    pub n: usize,
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Input spatial size `[d, h, w]`.
    pub i: [usize; 3],
}

/// The (input offset, kernel tap) pairs an output of parity `phase` reads along one axis.
fn taps(phase: usize) -> &'static [(usize, usize)] {
    if phase == 0 {
        &[(0, 1)]
    } else {
        &[(0, 2), (1, 0)]
    }
}

/// One phase's packed weights and tap-row offsets into a work item's slab.
struct Phase {
    pack: Packed,
    offs: Vec<usize>,
}

fn phase(g: &UpGeom, w: &[f32], (pz, py, px): (usize, usize, usize), pad: [usize; 3]) -> Phase {
    let (tz, ty, tx) = (taps(pz), taps(py), taps(px));
    let per = tz.len() * ty.len() * tx.len();
    let depth = g.cin * per;
    let mut a = vec![0.0f32; g.cout * depth];
    let mut offs = Vec::with_capacity(depth);
    let [hp, wp] = [pad[1], pad[2]];
    let vol = pad[0] * hp * wp;
    for ci in 0..g.cin {
        for &(dz, kz) in tz {
            for &(dy, ky) in ty {
                for &(dx, kx) in tx {
                    let k = offs.len();
                    offs.push(ci * vol + (dz * hp + dy) * wp + dx);
                    for co in 0..g.cout {
                        a[co * depth + k] = w[((ci * g.cout + co) * 3 + kz) * 9 + ky * 3 + kx];
                    }
                }
            }
        }
    }
    Phase {
        pack: micro::pack_a(&a, g.cout, depth, depth, 1, g.i[2]),
        offs,
    }
}

/// The input lines output row (`jz`, `jy`) of image `n` reads: planes `jz`, `jz + 1` and rows
/// `jy`, `jy + 1` of every channel, each line with one zero appended, lines past the input's
/// far planes or rows zero (`[cin][2][2][w + 1]`, the layout of `pad`). A slab per work item
/// rather than one padded copy of the whole input: about 15 MB less peak memory.
fn slab(g: &UpGeom, x: &[f32], n: usize, (jz, jy): (usize, usize), s: &mut [f32]) {
    let [d, h, w] = g.i;
    s.fill(0.0);
    for c in 0..g.cin {
        for (dz, z) in [(0, jz), (1, jz + 1)] {
            for (dy, y) in [(0, jy), (1, jy + 1)] {
                if z < d && y < h {
                    let src = &x[(((n * g.cin + c) * d + z) * h + y) * w..][..w];
                    s[((c * 2 + dz) * 2 + dy) * (w + 1)..][..w].copy_from_slice(src);
                }
            }
        }
    }
}

/// The transposed convolution of f32 data written into `y` (`n * cout * 8 * d * h * w` values,
/// every one overwritten), bias `b` added, its loop on `par`. Panics without a register-blocked
/// kernel (see `fast_kernel`): the caller chooses this path.
pub fn conv_up_into(
    g: &UpGeom,
    x: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    y: &mut [f32],
    par: &dyn Parallel,
) {
    assert!(
        micro::enabled(),
        "conv_up_into without a register-blocked kernel"
    );
    let [d, h, wi] = g.i;
    let (od, oh, ow) = (2 * d, 2 * h, 2 * wi);
    assert_eq!(x.len(), g.n * g.cin * d * h * wi, "input buffer size");
    assert_eq!(w.len(), g.cin * g.cout * 27, "weight buffer size");
    assert_eq!(y.len(), g.n * g.cout * od * oh * ow, "output buffer size");
    assert!(b.is_none_or(|b| b.len() == g.cout), "bias size");
    let pad = [2, 2, wi + 1];
    let phases: Vec<Phase> = (0..8)
        .map(|p| phase(g, w, (p >> 2, (p >> 1) & 1, p & 1), pad))
        .collect();
    let osz = od * oh * ow;
    let yp = SyncPtr(y.as_mut_ptr());
    for n in 0..g.n {
        // one item per input row (jz, jy): the four output rows it feeds, both x phases of
        // each, so no two items share an output row and each slab serves four rows
        par.for_each(d * h, &|it| {
            let (jz, jy) = (it / h, it % h);
            let mut xs = vec![0.0f32; g.cin * 4 * pad[2]];
            slab(g, x, n, (jz, jy), &mut xs);
            let mut row = vec![0.0f32; g.cout * wi];
            for (p, ph) in phases.iter().enumerate() {
                let (oz, oy, px) = (2 * jz + (p >> 2), 2 * jy + ((p >> 1) & 1), p & 1);
                let c = Mat {
                    ptr: row.as_mut_ptr(),
                    ld: wi,
                };
                // SAFETY: a kernel is enabled (asserted); every tap row `offs[k] + x` (x < wi)
                // lies inside the slab, whose lines past the input are zero; `row` holds cout
                // rows of wi.
                unsafe {
                    let bl = BLayout::Offsets(&ph.offs);
                    let st = Store::default();
                    micro::gemm_packed(
                        &ph.pack,
                        g.cout,
                        ph.offs.len(),
                        xs.as_ptr(),
                        bl,
                        &c,
                        wi,
                        st,
                    );
                }
                for co in 0..g.cout {
                    let bias = b.map_or(0.0, |b| b[co]);
                    // SAFETY: item (jz, jy) alone writes output rows (2 jz + 0/1, 2 jy + 0/1).
                    let dst = unsafe {
                        let at = (n * g.cout + co) * osz + (oz * oh + oy) * ow;
                        std::slice::from_raw_parts_mut(yp.get().add(at), ow)
                    };
                    for (o, &v) in dst
                        .iter_mut()
                        .skip(px)
                        .step_by(2)
                        .zip(&row[co * wi..][..wi])
                    {
                        *o = v + bias;
                    }
                }
            }
        });
    }
}
