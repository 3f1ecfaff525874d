//! Integer-factor resampling of planes, for running the core graph on upsampled views.
//!
//! The core's finest stage works at 1/2 resolution, so on views upsampled by 2 it resolves
//! depth edges at the input's full resolution (see [`super::fusion`]). Upsampling is bicubic
//! (Keys' kernel with a = -0.75, pixel centres at half-integers, edges replicated: what OpenCV's
//! `INTER_CUBIC` does, on which the gain was first measured); downsampling back is the mean of
//! each factor x factor block, the exact inverse of a box-filtered upsampling and the average of
//! the disparities the finer grid found inside each output pixel.

use cbem_core::plane::Plane;

/// Keys' cubic convolution coefficient (OpenCV's choice; Catmull-Rom would be -0.5).
const A: f32 = -0.75;

/// Kernel weights of the four taps at offsets -1, 0, 1, 2 for a fractional position `t`.
fn cubic_taps(t: f32) -> [f32; 4] {
    let near = |x: f32| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let far = |x: f32| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)]
}

/// For each output index of a 1-D upsampling by `factor` of `n` samples: the four clamped source
/// indices and their weights.
fn taps_1d(n: usize, factor: usize) -> Vec<([usize; 4], [f32; 4])> {
    let last = n as isize - 1;
    (0..n * factor)
        .map(|i| {
            let x = (i as f32 + 0.5) / factor as f32 - 0.5;
            let x0 = x.floor();
            let w = cubic_taps(x - x0);
            let x0 = x0 as isize;
            let idx = [-1isize, 0, 1, 2].map(|k| (x0 + k).clamp(0, last) as usize);
            (idx, w)
        })
        .collect()
}

/// The plane upsampled by an integer `factor` (1 returns a copy), bicubic, separable.
pub fn upsample_cubic(p: &Plane, factor: usize) -> Plane {
    assert!(factor >= 1, "upsampling factor must be at least 1");
    if factor == 1 {
        return p.clone();
    }
    let (w, h) = (p.width, p.height);
    let (ow, oh) = (w * factor, h * factor);
    let tx = taps_1d(w, factor);
    let ty = taps_1d(h, factor);
    // rows first: h x ow
    let mut rows = vec![0f32; h * ow];
    for y in 0..h {
        let src = &p.data[y * w..(y + 1) * w];
        let dst = &mut rows[y * ow..(y + 1) * ow];
        for (o, (idx, wt)) in dst.iter_mut().zip(&tx) {
            *o = (0..4).map(|k| src[idx[k]] * wt[k]).sum();
        }
    }
    let mut out = vec![0f32; oh * ow];
    for (y, (idx, wt)) in ty.iter().enumerate() {
        let dst = &mut out[y * ow..(y + 1) * ow];
        for (k, &i) in idx.iter().enumerate() {
            let src = &rows[i * ow..(i + 1) * ow];
            let c = wt[k];
            for (o, &s) in dst.iter_mut().zip(src) {
                *o += c * s;
            }
        }
    }
    Plane::new(ow, oh, out)
}

/// The plane enlarged by an integer `factor`, each value repeated over a factor x factor block
/// and times `gain` (`factor` turns disparities in input pixels into upsampled pixels). Used for
/// the seeds of the upscaled last stage, whose graph averages blocks again: nearest keeps that
/// average the input's own (docs/DESIGN.md §8).
pub fn upsample_nearest(p: &Plane, factor: usize, gain: f32) -> Plane {
    assert!(factor >= 1, "upsampling factor must be at least 1");
    let ow = p.width * factor;
    let mut out = Vec::with_capacity(ow * p.height * factor);
    for row in p.data.chunks_exact(p.width.max(1)) {
        let start = out.len();
        out.extend(
            row.iter()
                .flat_map(|&v| std::iter::repeat_n(v * gain, factor)),
        );
        for _ in 1..factor {
            out.extend_from_within(start..start + ow);
        }
    }
    Plane::new(ow, p.height * factor, out)
}

/// The plane reduced by an integer `factor`: the mean of each factor x factor block, times
/// `gain` (1 / factor turns disparities in upsampled pixels back into input pixels). Its size
/// must be a multiple of `factor`.
pub fn downsample_mean(p: &Plane, factor: usize, gain: f32) -> Plane {
    assert!(factor >= 1 && p.width.is_multiple_of(factor) && p.height.is_multiple_of(factor));
    let (ow, oh) = (p.width / factor, p.height / factor);
    let mut out = vec![0f32; ow * oh];
    for y in 0..p.height {
        let src = &p.data[y * p.width..(y + 1) * p.width];
        let dst = &mut out[(y / factor) * ow..(y / factor + 1) * ow];
        for (o, block) in dst.iter_mut().zip(src.chunks_exact(factor)) {
            *o += block.iter().sum::<f32>();
        }
    }
    let k = gain / (factor * factor) as f32;
    out.iter_mut().for_each(|v| *v *= k);
    Plane::new(ow, oh, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_up_then_mean_down_is_the_identity_times_the_gains() {
        let p = ramp(5, 3);
        let up = upsample_nearest(&p, 3, 2.0);
        assert_eq!((up.width, up.height), (15, 9));
        assert_eq!(up.get(7, 4), 2.0 * p.get(2, 1));
        let back = downsample_mean(&up, 3, 0.5);
        for (a, b) in back.data.iter().zip(&p.data) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
    }

    fn ramp(w: usize, h: usize) -> Plane {
        let data = (0..w * h)
            .map(|i| 0.5 + 0.25 * (i % w) as f32 - 0.125 * (i / w) as f32)
            .collect();
        Plane::new(w, h, data)
    }

    #[test]
    fn kernel_interpolates_and_sums_to_one() {
        for t in [0.0f32, 0.25, 0.5, 0.75, 0.99] {
            let s: f32 = cubic_taps(t).iter().sum();
            assert!((s - 1.0).abs() < 1e-6, "t {t}: taps sum to {s}");
        }
        assert_eq!(cubic_taps(0.0), [0.0, 1.0, 0.0, 0.0]);
        // the scale-2 phases OpenCV uses: t = 0.25 and 0.75, mirror images of each other
        let (a, b) = (cubic_taps(0.25), cubic_taps(0.75));
        for k in 0..4 {
            assert!((a[k] - b[3 - k]).abs() < 1e-6);
        }
    }

    #[test]
    fn upsampling_matches_opencv_and_keeps_constants() {
        let c = Plane::new(5, 4, vec![0.375; 20]);
        let u = upsample_cubic(&c, 2);
        assert_eq!((u.width, u.height), (10, 8));
        assert!(u.data.iter().all(|&v| (v - 0.375).abs() < 1e-6));
        // cv2.resize(a, (8, 6), interpolation=cv2.INTER_CUBIC) of this float32 array, OpenCV
        // 4.13 (opencv-python-headless), printed to 7 digits
        let a = Plane::new(
            4,
            3,
            vec![0.1, 0.9, 0.3, 0.5, 0.7, 0.2, 0.8, 0.0, 0.4, 0.6, 0.1, 1.0],
        );
        let want = [
            -0.062117, 0.2745758, 0.8381439, 0.897313, 0.4126053, 0.2398437, 0.4579834, 0.5849517,
            0.1957687, 0.3656052, 0.6489273, 0.7155152, 0.5294799, 0.3878036, 0.3609451, 0.3424575,
            0.6251603, 0.5168106, 0.3328415, 0.4140382, 0.7294922, 0.6368484, 0.1939682,
            -0.0715775, 0.745781, 0.5701172, 0.2748657, 0.2927689, 0.6240463, 0.6266022, 0.3084931,
            0.1189514, 0.4895157, 0.4954223, 0.5077392, 0.4201889, 0.2726883, 0.362851, 0.6398468,
            0.8064514, 0.3394791, 0.4520553, 0.6451187, 0.4935577, 0.0615326, 0.2057297, 0.8392837,
            1.2193009,
        ];
        let u = upsample_cubic(&a, 2);
        for (i, (&g, &w)) in u.data.iter().zip(&want).enumerate() {
            // 1e-5: float32 rounding of a 16-tap sum, and the 7 printed digits
            assert!((g - w).abs() < 1e-5, "pixel {i}: {g} vs OpenCV {w}");
        }
        let p = ramp(12, 10);
        assert_eq!(upsample_cubic(&p, 1), p);
    }

    #[test]
    fn block_mean_inverts_upsampling_of_a_ramp_and_scales() {
        let p = ramp(12, 10);
        for f in [2usize, 3] {
            let back = downsample_mean(&upsample_cubic(&p, f), f, 1.0);
            assert_eq!((back.width, back.height), (12, 10));
            // exact inside; the replicated border bends the ramp near the edges
            for y in 2..8 {
                for x in 2..10 {
                    let (a, b) = (back.data[y * 12 + x], p.data[y * 12 + x]);
                    assert!((a - b).abs() < 1e-5, "factor {f} ({x}, {y}): {a} vs {b}");
                }
            }
        }
        let two = Plane::new(4, 2, vec![2.0, 4.0, 6.0, 8.0, 2.0, 4.0, 6.0, 8.0]);
        let d = downsample_mean(&two, 2, 0.5);
        assert_eq!(d.data, vec![1.5, 3.5]);
    }
}
