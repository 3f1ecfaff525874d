//! Training-time augmentation: random crops and per-view photometric jitter.

use super::sample::StereoSample;
use crate::plane::Plane;
use rand::Rng;

/// Crops the same `w` x `h` window out of both views and the ground truth.
///
/// Rectified pairs share rows and a disparity is a horizontal offset between the views' own
/// coordinates, so one window for both keeps every disparity value valid unchanged. Where the
/// image is smaller than the crop in a dimension, that dimension is kept whole (the result is
/// smaller than asked, never padded): padding would invent pixels the losses would then fit.
/// The GeoTIFF tags are dropped because the tie point no longer applies to the window.
pub fn random_crop(sample: &StereoSample, w: usize, h: usize, rng: &mut impl Rng) -> StereoSample {
    let (iw, ih) = (sample.left.width, sample.left.height);
    let (cw, ch) = (w.min(iw), h.min(ih));
    let x0 = if iw > cw {
        rng.random_range(0..=iw - cw)
    } else {
        0
    };
    let y0 = if ih > ch {
        rng.random_range(0..=ih - ch)
    } else {
        0
    };
    crop_at(sample, x0, y0, cw, ch)
}

/// The centred window of at most `max_side` x `max_side` (validation: the same pixels every
/// epoch, bounded cost whatever the pair's size).
pub fn center_crop(sample: &StereoSample, max_side: usize) -> StereoSample {
    let (iw, ih) = (sample.left.width, sample.left.height);
    let (cw, ch) = (iw.min(max_side), ih.min(max_side));
    crop_at(sample, (iw - cw) / 2, (ih - ch) / 2, cw, ch)
}

fn crop_at(sample: &StereoSample, x0: usize, y0: usize, cw: usize, ch: usize) -> StereoSample {
    StereoSample {
        name: sample.name.clone(),
        left: sample.left.crop(x0, y0, cw, ch),
        right: sample.right.crop(x0, y0, cw, ch),
        disp: sample.disp.as_ref().map(|d| d.crop(x0, y0, cw, ch)),
        geo: None,
    }
}

/// Random radiometric change applied to each view independently (satellite views are taken
/// minutes or days apart, under different sun and atmosphere): v' = gain * v^gamma + offset +
/// noise, clamped to [0, 1]. Each range is (low, high), sampled uniformly per call.
#[derive(Clone, Debug, PartialEq)]
pub struct PhotometricAug {
    /// Multiplicative gain range.
    pub gain: (f32, f32),
    /// Additive offset range.
    pub offset: (f32, f32),
    /// Gamma exponent range.
    pub gamma: (f32, f32),
    /// Standard deviation of the added Gaussian noise (the std itself is drawn in [0, this]).
    pub noise_std: f32,
}

impl Default for PhotometricAug {
    fn default() -> Self {
        PhotometricAug {
            gain: (0.8, 1.2),
            offset: (-0.05, 0.05),
            gamma: (0.8, 1.25),
            noise_std: 0.02,
        }
    }
}

fn uniform(rng: &mut impl Rng, (lo, hi): (f32, f32)) -> f32 {
    // Not `random_range`: that panics on an empty range, and a config with lo == hi is valid.
    lo + (hi - lo) * rng.random::<f32>()
}

/// One standard normal sample (Box-Muller), to avoid a dependency on rand_distr.
pub(crate) fn gaussian(rng: &mut impl Rng) -> f32 {
    let u1: f32 = 1.0 - rng.random::<f32>(); // (0, 1]
    let u2: f32 = rng.random::<f32>();
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

impl PhotometricAug {
    /// Applies one random draw of the transform to `plane` in place.
    ///
    /// The transform acts on the view divided by its own maximum, then scales back: a GaoFen-7
    /// 11-bit band stored in 16 bits lies in [0, 0.03] after the full-scale division, where an
    /// absolute offset of -0.05 or noise of 0.02 would erase it. Dividing by the maximum makes
    /// the augmentation as strong on such a band as on a full-range 8-bit one (docs/DESIGN.md
    /// §4.4); on views that reach 1.0 it is the plain transform.
    pub fn apply(&self, plane: &mut Plane, rng: &mut impl Rng) {
        let gain = uniform(rng, self.gain);
        let offset = uniform(rng, self.offset);
        let gamma = uniform(rng, self.gamma).max(1e-3);
        let std = self.noise_std.max(0.0) * rng.random::<f32>();
        let top = plane
            .data
            .iter()
            .copied()
            .filter(|v| v.is_finite())
            .fold(0f32, f32::max)
            .min(1.0);
        if top <= 0.0 {
            return; // a black view has nothing to jitter
        }
        for v in plane.data.iter_mut() {
            let base = (*v / top).clamp(0.0, 1.0).powf(gamma);
            let n = if std > 0.0 { std * gaussian(rng) } else { 0.0 };
            *v = top * (gain * base + offset + n).clamp(0.0, 1.0);
        }
    }
}

/// Shifts `plane` down by `dy` pixels (fractional, either sign) with linear interpolation
/// between rows and the edge rows replicated: the residual vertical parallax of real
/// epipolar-rectified satellite pairs (-2.5 .. +1.25 px measured on lidar tiles), which the
/// synthetic pairs lack (docs/DESIGN.md §4.1).
pub fn vertical_shift(plane: &mut Plane, dy: f32) {
    if dy == 0.0 || !dy.is_finite() || plane.height == 0 {
        return;
    }
    let (w, h) = (plane.width, plane.height);
    let src = plane.data.clone();
    let last = (h - 1) as f32;
    for y in 0..h {
        let sy = (y as f32 - dy).clamp(0.0, last);
        let y0 = sy.floor() as usize;
        let y1 = (y0 + 1).min(h - 1);
        let t = sy - y0 as f32;
        for x in 0..w {
            plane.data[y * w + x] = (1.0 - t) * src[y0 * w + x] + t * src[y1 * w + x];
        }
    }
}

/// Draws the vertical offset of one right view: uniform in [-max, max], 0 when `max` is 0.
pub fn draw_vshift(max: f32, rng: &mut impl Rng) -> f32 {
    if max > 0.0 {
        uniform(rng, (-max, max))
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn sample(w: usize, h: usize) -> StereoSample {
        let ramp = |k: f32| Plane::new(w, h, (0..w * h).map(|i| i as f32 * k).collect());
        StereoSample {
            name: "s".into(),
            left: ramp(1.0),
            right: ramp(2.0),
            disp: Some(ramp(3.0)),
            geo: None,
        }
    }

    #[test]
    fn crop_uses_one_window() {
        let s = sample(40, 30);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut seen = std::collections::HashSet::new();
        for _ in 0..20 {
            let c = random_crop(&s, 16, 8, &mut rng);
            assert_eq!((c.left.width, c.left.height), (16, 8));
            let i0 = c.left.data[0];
            // The same source pixel in every plane.
            assert_eq!(c.right.data[0], 2.0 * i0);
            assert_eq!(c.disp.as_ref().unwrap().data[0], 3.0 * i0);
            let (x0, y0) = (i0 as usize % 40, i0 as usize / 40);
            assert!(x0 + 16 <= 40 && y0 + 8 <= 30);
            assert_eq!(c.left.get(15, 7), ((y0 + 7) * 40 + x0 + 15) as f32);
            seen.insert((x0, y0));
        }
        assert!(seen.len() > 5, "crops should vary");
        let whole = random_crop(&s, 64, 8, &mut rng);
        assert_eq!((whole.left.width, whole.left.height), (40, 8));
    }

    #[test]
    fn photometric_deterministic_and_bounded() {
        let aug = PhotometricAug {
            gain: (0.5, 2.0),
            offset: (-0.3, 0.3),
            ..Default::default()
        };
        let base = Plane::new(64, 4, (0..256).map(|i| i as f32 / 255.0).collect());
        let run = |seed| {
            let mut p = base.clone();
            aug.apply(&mut p, &mut ChaCha8Rng::seed_from_u64(seed));
            p
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7), run(8));
        for seed in 0..20 {
            let p = run(seed);
            assert!(p.data.iter().all(|v| (0.0..=1.0).contains(v)));
            assert_ne!(p, base);
        }
        // Identity settings leave the image unchanged.
        let id = PhotometricAug {
            gain: (1.0, 1.0),
            offset: (0.0, 0.0),
            gamma: (1.0, 1.0),
            noise_std: 0.0,
        };
        let mut p = base.clone();
        id.apply(&mut p, &mut ChaCha8Rng::seed_from_u64(3));
        assert_eq!(p, base);
    }

    #[test]
    fn photometric_is_scale_invariant() {
        // An 11-bit band in 16 bits and the same band at full range get the same jitter.
        let aug = PhotometricAug::default();
        let full = Plane::new(64, 4, (0..256).map(|i| i as f32 / 255.0).collect());
        let mut dim = full.clone();
        dim.data.iter_mut().for_each(|v| *v *= 2047.0 / 65535.0);
        let (mut a, mut b) = (full.clone(), dim.clone());
        aug.apply(&mut a, &mut ChaCha8Rng::seed_from_u64(4));
        aug.apply(&mut b, &mut ChaCha8Rng::seed_from_u64(4));
        let k = 2047.0 / 65535.0;
        for (x, y) in a.data.iter().zip(&b.data) {
            assert!((x * k - y).abs() < 1e-6, "{x} {y}");
        }
        // and the dim band keeps its structure: not flattened to zeros by the offset
        assert!(b.data.iter().filter(|v| **v > 0.0).count() > 200);
    }

    #[test]
    fn vertical_shift_moves_rows() {
        let mut p = Plane::new(3, 5, (0..15).map(|i| (i / 3) as f32).collect());
        vertical_shift(&mut p, 1.0);
        assert_eq!(p.get(1, 0), 0.0); // edge row replicated
        assert_eq!(p.get(1, 3), 2.0);
        let mut q = Plane::new(3, 5, (0..15).map(|i| (i / 3) as f32).collect());
        vertical_shift(&mut q, -0.5);
        assert!((q.get(0, 1) - 1.5).abs() < 1e-6);
        assert_eq!(q.get(0, 4), 4.0);
        let mut r = q.clone();
        vertical_shift(&mut r, 0.0);
        assert_eq!(r, q);
    }

    #[test]
    fn gaussian_moments() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let xs: Vec<f32> = (0..20000).map(|_| gaussian(&mut rng)).collect();
        let m = xs.iter().sum::<f32>() / xs.len() as f32;
        let v = xs.iter().map(|x| (x - m) * (x - m)).sum::<f32>() / xs.len() as f32;
        assert!(m.abs() < 0.03 && (v - 1.0).abs() < 0.05, "{m} {v}");
    }
}
