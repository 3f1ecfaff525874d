//! Small tall objects: the ground-truth pixels that stand far above their local ground, where a
//! coarse-to-fine cascade flattens tree crowns (docs/DESIGN.md §2.3).
//!
//! The local ground is the ground truth's morphological opening over a square window wider than
//! the objects of interest, so buildings wider than the window stay ground and crowns, masts
//! and narrow towers stand out. Whether height raises or lowers disparity depends on the pair's
//! geometry (the synthetic pairs draw the sign), so each image takes the direction in which its
//! residual against the local median reaches further: scenes are mostly ground, with objects on
//! one side of it.

use super::pixel::gt_valid;
use std::collections::VecDeque;

/// Side of the square window of the local ground, in pixels: wider than a crown of radius 13 px
/// (a 4 m crown at 0.3 m) so that the opening removes it.
pub const GROUND_WINDOW: usize = 41;

/// Height above the local ground, in disparity pixels, from which a pixel counts as raised: the
/// figure the held-back real tiles were reported with.
pub const RAISED_PX: f32 = 15.0;

/// Running minimum (or maximum, `max`) of `v` over windows of `2 r + 1` samples with stride
/// `step`, `n` samples from `start`; non-finite samples are skipped (a window of only skipped
/// samples gives the skipped value's infinity).
fn running(v: &mut [f32], start: usize, step: usize, n: usize, r: usize, max: bool) {
    let at = |i: usize| start + i * step;
    let better = |a: f32, b: f32| if max { a >= b } else { a <= b };
    let empty = if max {
        f32::NEG_INFINITY
    } else {
        f32::INFINITY
    };
    let src: Vec<f32> = (0..n)
        .map(|i| {
            let x = v[at(i)];
            if x.is_finite() {
                x
            } else {
                empty
            }
        })
        .collect();
    let mut q: VecDeque<usize> = VecDeque::new();
    let mut next = 0;
    for i in 0..n {
        while next < n && next <= i + r {
            while q.back().is_some_and(|&j| better(src[next], src[j])) {
                q.pop_back();
            }
            q.push_back(next);
            next += 1;
        }
        while q.front().is_some_and(|&j| j + r < i) {
            q.pop_front();
        }
        v[at(i)] = q.front().map_or(empty, |&j| src[j]);
    }
}

/// Separable square min (erosion) or max (dilation) filter of side `2 r + 1`.
fn filter(v: &[f32], w: usize, h: usize, r: usize, max: bool) -> Vec<f32> {
    let mut o = v.to_vec();
    for y in 0..h {
        running(&mut o, y * w, 1, w, r, max);
    }
    for x in 0..w {
        running(&mut o, x, w, h, r, max);
    }
    o
}

/// The 99th percentile of the finite values of `v`, or 0 when there are none.
fn p99(v: impl Iterator<Item = f32>) -> f32 {
    let mut f: Vec<f32> = v.filter(|x| x.is_finite()).collect();
    if f.is_empty() {
        return 0.0;
    }
    let k = (f.len() - 1) * 99 / 100;
    *f.select_nth_unstable_by(k, f32::total_cmp).1
}

/// Subsampling step of the direction test: every 4th pixel of every 4th row.
const SIGN_STEP: usize = 4;

/// +1 when objects raise the disparity (`valid`: ground truth, NaN where not valid), -1 when they
/// lower it. The residual against the local median (over the ground window, on every
/// [`SIGN_STEP`]th pixel) is ~0 on the ground and on the gaps between objects, since objects
/// cover less than half of any window; its longer tail is the objects' side.
fn height_sign(valid: &[f32], w: usize, h: usize) -> f32 {
    let (sw, sh) = (w.div_ceil(SIGN_STEP), h.div_ceil(SIGN_STEP));
    let sub: Vec<f32> = (0..sw * sh)
        .map(|i| valid[(i / sw) * SIGN_STEP * w + (i % sw) * SIGN_STEP])
        .collect();
    let r = (GROUND_WINDOW / SIGN_STEP / 2) as isize;
    let mut resid = Vec::with_capacity(sub.len());
    let mut win = Vec::new();
    for y in 0..sh as isize {
        for x in 0..sw as isize {
            let v = sub[y as usize * sw + x as usize];
            if !v.is_finite() {
                continue;
            }
            win.clear();
            for yy in (y - r).max(0)..(y + r + 1).min(sh as isize) {
                for xx in (x - r).max(0)..(x + r + 1).min(sw as isize) {
                    let u = sub[yy as usize * sw + xx as usize];
                    if u.is_finite() {
                        win.push(u);
                    }
                }
            }
            let m = win.len() / 2;
            let med = *win.select_nth_unstable_by(m, f32::total_cmp).1;
            resid.push(v - med);
        }
    }
    if p99(resid.iter().copied()) >= p99(resid.iter().map(|v| -v)) {
        1.0
    } else {
        -1.0
    }
}

/// Height of each pixel above its local ground in disparity pixels (`w` x `h` ground truth, the
/// valid pixels of [dmin, dmax)), in the image's own height direction; NaN where the ground
/// truth is not valid.
pub fn height_above_ground(gt: &[f32], w: usize, h: usize, dmin: f32, dmax: f32) -> Vec<f32> {
    assert_eq!(gt.len(), w * h, "ground truth is not w x h");
    let r = GROUND_WINDOW / 2;
    let valid: Vec<f32> = gt
        .iter()
        .map(|&g| if gt_valid(g, dmin, dmax) { g } else { f32::NAN })
        .collect();
    // the opening of the image turned so that objects point up: the top-hat is their height
    let sign = height_sign(&valid, w, h);
    let up: Vec<f32> = valid.iter().map(|g| sign * g).collect();
    let opening = filter(&filter(&up, w, h, r, false), w, h, r, true);
    up.iter().zip(&opening).map(|(g, o)| g - o).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A ramp with six 5x5 "crowns" 20 px above it (1.25 % of the pixels, enough to tip the 99th
    /// percentile) and a 60x60 "roof" 10 px above it.
    fn scene(sign: f32) -> (Vec<f32>, usize, usize) {
        let (w, h) = (120, 100);
        let mut g = vec![0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let mut z = 0.05 * x as f32;
                if (20..25).contains(&x) && (y % 15) < 5 && y < 90 {
                    z += 20.0;
                }
                if (50..110).contains(&x) && (20..80).contains(&y) {
                    z += 10.0;
                }
                g[y * w + x] = sign * z;
            }
        }
        g[0] = crate::contract::INVALID_DISP;
        (g, w, h)
    }

    #[test]
    fn crowns_stand_out_and_wide_roofs_are_ground_in_either_direction() {
        for sign in [1.0, -1.0] {
            let (g, w, h) = scene(sign);
            let a = height_above_ground(&g, w, h, -64.0, 64.0);
            assert!(a[0].is_nan());
            let crown = a[32 * w + 22];
            // the ramp (0.05 px a pixel) moves an opening by up to slope x half window = 1 px
            let tol = 0.05 * (GROUND_WINDOW / 2) as f32 + 0.1;
            assert!((crown - 20.0).abs() < tol, "sign {sign}: crown {crown}");
            let roof = a[50 * w + 80];
            assert!(roof.abs() < tol, "sign {sign}: roof {roof}");
            let raised = a.iter().filter(|&&v| v > RAISED_PX).count();
            assert_eq!(raised, 150, "sign {sign}");
        }
    }

    #[test]
    fn running_min_matches_a_scan() {
        let mut v = vec![3.0, f32::NAN, 1.0, 4.0, 1.5, 9.0, 2.0, 6.0];
        let want: Vec<f32> = (0..v.len())
            .map(|i| {
                v[i.saturating_sub(2)..(i + 3).min(v.len())]
                    .iter()
                    .copied()
                    .filter(|x| x.is_finite())
                    .fold(f32::INFINITY, f32::min)
            })
            .collect();
        let n = v.len();
        running(&mut v, 0, 1, n, 2, false);
        assert_eq!(v, want);
    }
}
