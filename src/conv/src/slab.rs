//! The stride-1 forward convolution on padded slabs: each work item pads only the input lines
//! its output rows read, into a buffer of about a megabyte, instead of one padded copy of the
//! whole input volume. Same arithmetic as the implicit-GEMM path (the same packed weights, tap
//! order and register-blocked kernel, so the same sums in the same order); what changes is the
//! peak memory of inference, where one input volume of a cost volume stage is over 100 MB
//! (docs/DESIGN.md §8).

use crate::geom::{Geom, Parallel, SyncPtr};
use crate::implicit::RowJob;

/// Floats a slab is sized for: about 1 MB, a per-core L2.
const SLAB_FLOATS: usize = 256 << 10;

/// The slab geometry of one convolution: output rows per item and the strides inside a slab
/// (`[channel][kernel depth][row][padded line]`), in slab entries (f32 values here, bf16
/// pairs in [`crate::bf16`], whose channels are pairs of input channels).
pub(crate) struct Slab {
    pub(crate) rows: usize,
    pub(crate) line: usize,
    pub(crate) plane: usize,
    pub(crate) chan: usize,
}

impl Slab {
    fn new(g: &Geom) -> Self {
        Self::sized(g, g.cin_g(), SLAB_FLOATS)
    }

    /// The geometry for `channels` slab channels in about `budget` entries.
    pub(crate) fn sized(g: &Geom, channels: usize, budget: usize) -> Self {
        let [kd, kh, _] = g.k;
        let line = g.i[2] + 2 * g.p[2];
        let per_row = channels * kd * line;
        let rows = (budget / per_row.max(1))
            .saturating_sub(kh - 1)
            .clamp(1, g.o[1]);
        let plane = (rows + kh - 1) * line;
        Slab {
            rows,
            line,
            plane,
            chan: kd * plane,
        }
    }

    /// Offset of kernel row (c, kz, ky, kx) from output pixel 0 of the slab's first row, in the
    /// weights' order, for `channels` slab channels.
    pub(crate) fn tap_offsets(&self, g: &Geom, channels: usize) -> Vec<usize> {
        let [kd, kh, kw] = g.k;
        let mut offs = Vec::with_capacity(channels * g.kvol());
        for c in 0..channels {
            for kz in 0..kd {
                for ky in 0..kh {
                    for kx in 0..kw {
                        offs.push(c * self.chan + kz * self.plane + ky * self.line + kx);
                    }
                }
            }
        }
        offs
    }

    /// The zero-padded slab of image `n`, group `gi`, output depth `z`, output rows from `y0`.
    fn fill(&self, g: &Geom, x: &[f32], (n, gi, z, y0): (usize, usize, usize, usize)) -> Vec<f32> {
        let [id, ih, iw] = g.i;
        let [pd, ph, pw] = g.p;
        let [kd, kh, _] = g.k;
        let mut s = vec![0.0f32; g.cin_g() * self.chan];
        for c in 0..g.cin_g() {
            let ch = (n * g.cin + gi * g.cin_g() + c) * id;
            for kz in 0..kd {
                let Some(zi) = (z + kz).checked_sub(pd).filter(|&v| v < id) else {
                    continue;
                };
                for r in 0..self.rows + kh - 1 {
                    let Some(yi) = (y0 + r).checked_sub(ph).filter(|&v| v < ih) else {
                        continue;
                    };
                    let src = &x[((ch + zi) * ih + yi) * iw..][..iw];
                    let at = c * self.chan + kz * self.plane + r * self.line + pw;
                    s[at..at + iw].copy_from_slice(src);
                }
            }
        }
        s
    }
}

/// Stride-1 forward convolution of f32 data into `y` on the register-blocked kernel, padding
/// per work item; `leaky` applies a leaky ReLU of that slope to each output row. The caller has
/// checked that a kernel is enabled and every stride is 1.
pub(crate) fn conv_fwd_slabs(
    g: &Geom,
    (x, w, b): (&[f32], &[f32], Option<&[f32]>),
    y: &mut [f32],
    par: &dyn Parallel,
    leaky: Option<f32>,
) {
    let [od, oh, ow] = g.o;
    let (osz, cout_g) = (g.osz(), g.cout_g());
    let slab = Slab::new(g);
    let offs = slab.tap_offsets(g, g.cin_g());
    let job = RowJob::new(g, w, &offs, b, leaky);
    let blocks = oh.div_ceil(slab.rows);
    let yp = SyncPtr(y.as_mut_ptr());
    par.for_each(g.n * g.groups * od * blocks, &|it| {
        let (yb, z) = (it % blocks, (it / blocks) % od);
        let (n, gi) = (it / blocks / od / g.groups, (it / blocks / od) % g.groups);
        let y0 = yb * slab.rows;
        let s = slab.fill(g, x, (n, gi, z, y0));
        let c0 = gi * cout_g;
        for oy in y0..(y0 + slab.rows).min(oh) {
            // SAFETY: item (n, gi, z, yb) alone writes these output rows; every tap of the row
            // lies inside the slab by construction.
            unsafe {
                let dst = yp.get().add((n * g.cout + c0) * osz + (z * oh + oy) * ow);
                job.run(gi, s.as_ptr().add((oy - y0) * slab.line), dst);
            }
        }
    });
}
