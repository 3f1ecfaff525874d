//! The register-blocked (implicit GEMM) paths: the kernel reads every tap row in place from a
//! phase-split padded copy of the input, so no im2col buffer is written.

use crate::geom::{Geom, Parallel, Rayon, SyncPtr};
use crate::micro::{self, BLayout, Mat, Store};

/// Zero-padded copy of the input in which every (image, channel, depth, row) line of the
/// padded width `wp` is split into `sw` phases (`col = phase + sw * q` is stored at
/// `phase * qlen + q`). Every kernel tap of every output pixel is then in bounds, and for any
/// W stride the tap row of consecutive output pixels is contiguous: the kernel reads it in place.
pub(crate) struct Padded {
    pub(crate) data: Vec<f32>,
    /// Padded depth and height.
    dp: usize,
    hp: usize,
    /// Length of one phase and of one split line (`sw * qlen`).
    qlen: usize,
    line: usize,
}

impl Padded {
    pub(crate) fn new(g: &Geom, x: &[f32]) -> Self {
        Self::new_on(g, x, &Rayon)
    }

    fn new_on(g: &Geom, x: &[f32], par: &dyn Parallel) -> Self {
        let [id, ih, iw] = g.i;
        let [pd, ph, pw] = g.p;
        let sw = g.s[2];
        let (dp, hp, wp) = (id + 2 * pd, ih + 2 * ph, iw + 2 * pw);
        let qlen = wp.div_ceil(sw);
        let line = sw * qlen;
        let vol = dp * hp * line;
        let mut data = vec![0.0f32; g.n * g.cin * vol];
        let dp_ = SyncPtr(data.as_mut_ptr());
        par.for_each(g.n * g.cin, &|nc| {
            // SAFETY: task nc alone writes the nc-th padded volume.
            let dst = unsafe { std::slice::from_raw_parts_mut(dp_.get().add(nc * vol), vol) };
            let src = &x[nc * g.isz()..][..g.isz()];
            for z in 0..id {
                for y in 0..ih {
                    let d = &mut dst[((z + pd) * hp + y + ph) * line..][..line];
                    let s = &src[(z * ih + y) * iw..][..iw];
                    if sw == 1 {
                        d[pw..pw + iw].copy_from_slice(s);
                    } else {
                        // Phase by phase, without a division per element.
                        for (phase, dq) in d.chunks_mut(qlen).enumerate() {
                            // q with pw <= phase + sw*q < pw + iw
                            let lo = pw.saturating_sub(phase).div_ceil(sw);
                            let hi = (pw + iw).saturating_sub(phase).div_ceil(sw).min(qlen);
                            for q in lo..hi {
                                dq[q] = s[phase + sw * q - pw];
                            }
                        }
                    }
                }
            }
        });
        Self {
            data,
            dp,
            hp,
            qlen,
            line,
        }
    }

    fn vol(&self) -> usize {
        self.dp * self.hp * self.line
    }

    /// Offset of kernel row (c, kz, ky, kx) from the position of output pixel 0 of a row.
    pub(crate) fn tap_offsets(&self, g: &Geom) -> Vec<usize> {
        let [kd, kh, kw] = g.k;
        let sw = g.s[2];
        let mut offs = Vec::with_capacity(g.kc());
        for c in 0..g.cin_g() {
            for kz in 0..kd {
                for ky in 0..kh {
                    for kx in 0..kw {
                        let tap = (kx % sw) * self.qlen + kx / sw;
                        offs.push(c * self.vol() + (kz * self.hp + ky) * self.line + tap);
                    }
                }
            }
        }
        offs
    }

    /// Offset of output row `r` (a (depth, height) pair) of image `n`, group `gi`.
    pub(crate) fn row_base(&self, g: &Geom, n: usize, gi: usize, r: usize) -> usize {
        let (oz, oy) = (r / g.o[1], r % g.o[1]);
        (n * g.cin + gi * g.cin_g()) * self.vol()
            + (oz * g.s[0] * self.hp + oy * g.s[1]) * self.line
    }
}

/// Unit-stride data gradient as a forward convolution of `dy` with the flipped, transposed
/// kernel and padding `k - 1 - p`: it then runs on the implicit-GEMM kernel with no col2im.
pub(crate) fn data_as_forward(g: &Geom, dy: &[f32], w: &[f32], b: Option<&[f32]>) -> Vec<f32> {
    let (cin_g, cout_g, kvol) = (g.cin_g(), g.cout_g(), g.kvol());
    let [kd, kh, kw] = g.k;
    let gt = Geom {
        n: g.n,
        cin: g.cout,
        cout: g.cin,
        groups: g.groups,
        i: g.o,
        o: g.i,
        k: g.k,
        s: [1; 3],
        p: [0, 1, 2].map(|a| g.k[a] - 1 - g.p[a]),
    };
    let mut wt = vec![0.0f32; w.len()];
    for gi in 0..g.groups {
        for co in 0..cout_g {
            for ci in 0..cin_g {
                let src = &w[((gi * cout_g + co) * cin_g + ci) * kvol..][..kvol];
                let dst = &mut wt[((gi * cin_g + ci) * cout_g + co) * kvol..][..kvol];
                for z in 0..kd {
                    for y in 0..kh {
                        for x in 0..kw {
                            dst[(z * kh + y) * kw + x] =
                                src[((kd - 1 - z) * kh + kh - 1 - y) * kw + kw - 1 - x];
                        }
                    }
                }
            }
        }
    }
    conv_fwd_implicit(&gt, dy, &wt, b)
}

/// Output rows per work item: enough items to balance the threads, few enough to amortise.
pub(crate) fn rows_per_item(g: &Geom, threads: usize) -> usize {
    let total = g.n * g.groups * g.rows();
    (total / (16 * threads.max(1))).clamp(1, 8)
}

/// Forward convolution as an implicit GEMM: the register-blocked kernel reads
/// each tap row straight from the padded input, so no im2col buffer is written at all.
pub(crate) fn conv_fwd_implicit(g: &Geom, x: &[f32], w: &[f32], b: Option<&[f32]>) -> Vec<f32> {
    let mut y = vec![0.0f32; g.n * g.cout * g.osz()];
    conv_fwd_implicit_into(g, x, w, b, &mut y);
    y
}

pub(crate) fn conv_fwd_implicit_into(
    g: &Geom,
    x: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    y: &mut [f32],
) {
    conv_fwd_implicit_on(g, x, w, b, y, &Rayon, None);
}

pub(crate) fn conv_fwd_implicit_on(
    g: &Geom,
    x: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    y: &mut [f32],
    par: &dyn Parallel,
    leaky: Option<f32>,
) {
    let (osz, ow, cout_g) = (g.osz(), g.o[2], g.cout_g());
    let xp = Padded::new_on(g, x, par);
    let offs = xp.tap_offsets(g);
    let job = RowJob::new(g, w, &offs, b, leaky);
    let rows = g.rows();
    let rpi = rows_per_item(g, par.threads());
    let per = rows.div_ceil(rpi);
    let yp = SyncPtr(y.as_mut_ptr());
    par.for_each(g.n * g.groups * per, &|it| {
        let (ng, ri) = (it / per, it % per);
        let (n, gi) = (ng / g.groups, ng % g.groups);
        let c0 = gi * cout_g;
        for r in ri * rpi..((ri + 1) * rpi).min(rows) {
            // SAFETY: item (n, gi, rows) alone writes these output rows; B reads stay inside
            // the padded input by construction.
            unsafe {
                let dst = yp.get().add((n * g.cout + c0) * osz + r * ow);
                let src = xp.data.as_ptr().add(xp.row_base(g, n, gi, r));
                job.run(gi, src, dst);
            }
        }
    });
}

/// What every output row of a register-blocked forward pass shares: each group's packed
/// weights, the tap offsets, the bias and the fused activation.
pub(crate) struct RowJob<'a> {
    packs: Vec<micro::Packed>,
    offs: &'a [usize],
    g: &'a Geom,
    b: Option<&'a [f32]>,
    leaky: Option<f32>,
}

impl<'a> RowJob<'a> {
    /// The job of convolution `g` with weights `w` (each group's packed for the kernel), tap
    /// offsets `offs`, bias `b` and fused activation slope `leaky`.
    pub(crate) fn new(
        g: &'a Geom,
        w: &[f32],
        offs: &'a [usize],
        b: Option<&'a [f32]>,
        leaky: Option<f32>,
    ) -> Self {
        let (kc, cout_g) = (g.kc(), g.cout_g());
        let packs = (0..g.groups)
            .map(|gi| micro::pack_a(&w[gi * cout_g * kc..], cout_g, kc, kc, 1, g.o[2]))
            .collect();
        RowJob {
            packs,
            offs,
            g,
            b,
            leaky,
        }
    }

    /// One output row of group `gi`: the GEMM over the taps from `src`, its sums started at the
    /// bias and passed through the activation as they are stored (no pass over the row after).
    ///
    /// # Safety
    /// `dst` points at the row in channel `gi * cout_g` of an output with channel stride
    /// `osz`, that no other task writes; every tap `src + offs[k] + x` (x < ow) is readable.
    pub(crate) unsafe fn run(&self, gi: usize, src: *const f32, dst: *mut f32) {
        let g = self.g;
        let (osz, ow, cout_g) = (g.osz(), g.o[2], g.cout_g());
        let c0 = gi * cout_g;
        let c = Mat { ptr: dst, ld: osz };
        let bl = BLayout::Offsets(self.offs);
        let (pa, kc) = (&self.packs[gi], g.kc());
        let st = Store {
            accumulate: false,
            bias: self.b.map(|b| &b[c0..c0 + cout_g]),
            leaky: self.leaky,
        };
        micro::gemm_packed(pa, cout_g, kc, src, bl, &c, ow, st);
    }
}

/// `v = max(v, alpha v)` for `alpha` in [0, 1] (0: ReLU), in place.
pub(crate) fn leaky_relu(v: &mut [f32], alpha: f32) {
    for x in v {
        if *x < 0.0 {
            *x *= alpha;
        }
    }
}
