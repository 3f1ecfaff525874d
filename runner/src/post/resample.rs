//! Resampling of planes by an input scale, for running the core graph on upsampled views.
//!
//! The core's finest stage works at 1/2 resolution, so on views upsampled by 2 it resolves
//! depth edges at the input's full resolution (see [`super::fusion`]). Upsampling is bicubic
//! (Keys' kernel with a = -0.75, pixel centres at half-integers, edges replicated: what OpenCV's
//! `INTER_CUBIC` does, on which the gain was first measured); downsampling back is the mean over
//! each output pixel's footprint (a whole factor x factor block for whole scales), the exact
//! inverse of a box-filtered upsampling and the average of the disparities the finer grid found
//! inside each output pixel. A fractional scale's footprint covers parts of pixels, weighted by
//! their overlap (OpenCV's `INTER_AREA`).

use super::scale::Scale;
use cbem_core::plane::Plane;

/// Keys' cubic convolution coefficient (OpenCV's choice; Catmull-Rom would be -0.5).
const A: f32 = -0.75;

/// Kernel weights of the four taps at offsets -1, 0, 1, 2 for a fractional position `t`.
fn cubic_taps(t: f32) -> [f32; 4] {
    let near = |x: f32| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let far = |x: f32| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)]
}

/// For each output index of a 1-D upsampling of `n` samples to `out`: the four clamped source
/// indices and their weights.
fn taps_1d(n: usize, out: usize) -> Vec<([usize; 4], [f32; 4])> {
    let last = n as isize - 1;
    // exact for whole factors, so their sample positions are those of a plain factor division
    let ratio = out as f32 / n as f32;
    (0..out)
        .map(|i| {
            let x = (i as f32 + 0.5) / ratio - 0.5;
            let x0 = x.floor();
            let w = cubic_taps(x - x0);
            let x0 = x0 as isize;
            let idx = [-1isize, 0, 1, 2].map(|k| (x0 + k).clamp(0, last) as usize);
            (idx, w)
        })
        .collect()
}

/// The plane upsampled by `scale` to [`Scale::size`] of each axis (1 returns a copy), bicubic,
/// separable.
pub fn upsample_cubic(p: &Plane, scale: Scale) -> Plane {
    if scale.is_one() {
        return p.clone();
    }
    let (w, h) = (p.width, p.height);
    let (ow, oh) = (scale.size(w), scale.size(h));
    let tx = taps_1d(w, ow);
    let ty = taps_1d(h, oh);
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

/// The plane reduced to `w` x `h`: the mean over each output pixel's footprint, times `gain`.
/// Sizes that divide exactly take [`downsample_mean`]'s whole blocks; others weigh the pixels a
/// footprint covers by their overlap. A NaN inside a footprint makes that output NaN (a pixel
/// an upscaled run left uncomputed).
pub fn downsample_to(p: &Plane, w: usize, h: usize, gain: f32) -> Plane {
    assert!(w >= 1 && h >= 1 && p.width >= w && p.height >= h);
    let k = p.width / w;
    if p.width == k * w && p.height == k * h {
        return downsample_mean(p, k, gain);
    }
    let fx = footprints(p.width, w);
    let fy = footprints(p.height, h);
    let mut rows = vec![0f32; p.height * w];
    for y in 0..p.height {
        let src = &p.data[y * p.width..(y + 1) * p.width];
        for (o, (i0, wt)) in rows[y * w..(y + 1) * w].iter_mut().zip(&fx) {
            *o = wt.iter().zip(&src[*i0..]).map(|(a, b)| a * b).sum();
        }
    }
    let mut out = vec![0f32; w * h];
    for (y, (i0, wt)) in fy.iter().enumerate() {
        let dst = &mut out[y * w..(y + 1) * w];
        for (k, c) in wt.iter().enumerate() {
            let src = &rows[(i0 + k) * w..(i0 + k + 1) * w];
            for (o, &s) in dst.iter_mut().zip(src) {
                *o += c * s;
            }
        }
    }
    out.iter_mut().for_each(|v| *v *= gain);
    Plane::new(w, h, out)
}

/// For each of `out` samples of an axis of `n`: the first source index its footprint covers and
/// the weights of the covered sources (overlap / footprint length, summing to 1).
fn footprints(n: usize, out: usize) -> Vec<(usize, Vec<f32>)> {
    let r = n as f64 / out as f64;
    (0..out)
        .map(|j| {
            let (a, b) = (j as f64 * r, ((j + 1) as f64 * r).min(n as f64));
            let i0 = a.floor() as usize;
            let i1 = (b.ceil() as usize).min(n);
            let wt = (i0..i1)
                .map(|i| ((b.min(i as f64 + 1.0) - a.max(i as f64)) / r) as f32)
                .collect::<Vec<_>>();
            // drop vanishing overlaps at either end (rounding of j * r), so that a NaN outside
            // the footprint does not leak in through a zero weight
            let first = wt.iter().position(|&v| v > 1e-6).unwrap_or(0);
            let keep = wt.iter().rposition(|&v| v > 1e-6).map_or(first, |k| k + 1);
            (i0 + first, wt[first..keep].to_vec())
        })
        .collect()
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
        let u = upsample_cubic(&c, Scale::TWO);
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
        let u = upsample_cubic(&a, Scale::TWO);
        for (i, (&g, &w)) in u.data.iter().zip(&want).enumerate() {
            // 1e-5: float32 rounding of a 16-tap sum, and the 7 printed digits
            assert!((g - w).abs() < 1e-5, "pixel {i}: {g} vs OpenCV {w}");
        }
        let p = ramp(12, 10);
        assert_eq!(upsample_cubic(&p, Scale::ONE), p);
    }

    #[test]
    fn block_mean_inverts_upsampling_of_a_ramp_and_scales() {
        let p = ramp(12, 10);
        for f in [2usize, 3] {
            let s: Scale = f.to_string().parse().unwrap();
            let back = downsample_mean(&upsample_cubic(&p, s), f, 1.0);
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

    /// 1.5x: the area mean of the cubic upsampling gives a ramp back inside, the area mean keeps
    /// constants and the total, and it propagates NaN only into the footprints that hold it.
    #[test]
    fn fractional_scales_round_trip_a_ramp_and_keep_nan_local() {
        let p = ramp(12, 10);
        let up = upsample_cubic(&p, Scale::THREE_HALVES);
        assert_eq!((up.width, up.height), (18, 15));
        let back = downsample_to(&up, 12, 10, 1.0);
        for y in 2..8 {
            for x in 2..10 {
                let (a, b) = (back.get(x, y), p.get(x, y));
                // Keys' a = -0.75 reproduces a linear function only at phases 0 and 1/2: at
                // others it is off by up to 0.048 of the slope per axis (the ramp's: 0.25 and
                // 0.125 per px), which the 1.5x phases 1/6 and 5/6 reach.
                assert!((a - b).abs() < 0.048 * 0.375, "({x}, {y}): {a} vs {b}");
            }
        }
        let c = downsample_to(&Plane::new(7, 5, vec![0.25; 35]), 5, 3, 2.0);
        assert!(c.data.iter().all(|&v| (v - 0.5).abs() < 1e-6));
        // the footprints tile the source: means are kept (1e-5: float32 sums)
        let mean = |p: &Plane| p.data.iter().sum::<f32>() / p.data.len() as f32;
        let r = ramp(7, 5);
        assert!((mean(&downsample_to(&r, 4, 3, 1.0)) - mean(&r)).abs() < 1e-5);
        // output 1 of an axis of 3 -> 2 covers sources [1.5, 3): source 0 stays outside
        let mut q = Plane::new(3, 3, vec![1.0; 9]);
        q.data[0] = f32::NAN;
        let d = downsample_to(&q, 2, 2, 1.0);
        assert!(d.get(0, 0).is_nan());
        assert_eq!((d.get(1, 0), d.get(0, 1), d.get(1, 1)), (1.0, 1.0, 1.0));
        // an inexact ratio (898 / 513): every footprint's weights sum to 1 and start inside it
        for (i0, wt) in footprints(898, 513) {
            assert!((wt.iter().sum::<f32>() - 1.0).abs() < 1e-5);
            assert!(wt[0] > 1e-6 && i0 < 898);
        }
        // whole factors take the block mean
        let e = ramp(8, 6);
        assert_eq!(downsample_to(&e, 4, 3, 0.5), downsample_mean(&e, 2, 0.5));
    }
}
