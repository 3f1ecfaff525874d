//! `conv_up_into` (the runner's transposed 3-D convolution: 3x3x3, stride 2, padding 1, output
//! padding 1) against the definition, summed directly in f64. Skipped (with a message) without
//! a register-blocked kernel, where the runner keeps onnxruntime's ConvTranspose.

use cbem_conv::{conv_up_into, fast_kernel, Rayon, UpGeom};

mod common;
use common::values;

/// Bound on |got - want| relative to the sum of |terms|: an f32 sum of K terms is off by at
/// most K * 2^-24 of it, and the largest K here is 16 channels x 8 taps = 128 (7.6e-6).
const SUM_ORDER_TOL: f64 = 1e-5;

/// The input index and kernel tap pairs feeding output `o` along an axis of input size `n`:
/// o = 2 i - 1 + k.
fn feeds(o: usize, n: usize) -> Vec<(usize, usize)> {
    (0..3)
        .filter_map(|k| {
            let t = o + 1;
            (t >= k && (t - k).is_multiple_of(2) && (t - k) / 2 < n).then(|| ((t - k) / 2, k))
        })
        .collect()
}

fn reference(g: &UpGeom, x: &[f32], w: &[f32], b: &[f32]) -> Vec<(f64, f64)> {
    let [d, h, wi] = g.i;
    let mut out = Vec::new();
    for n in 0..g.n {
        for co in 0..g.cout {
            for oz in 0..2 * d {
                for oy in 0..2 * h {
                    for ox in 0..2 * wi {
                        let (mut v, mut mag) = (f64::from(b[co]), f64::from(b[co].abs()));
                        for ci in 0..g.cin {
                            for &(iz, kz) in &feeds(oz, d) {
                                for &(iy, ky) in &feeds(oy, h) {
                                    for &(ix, kx) in &feeds(ox, wi) {
                                        let xv =
                                            x[(((n * g.cin + ci) * d + iz) * h + iy) * wi + ix];
                                        let wv = w[((ci * g.cout + co) * 3 + kz) * 9 + ky * 3 + kx];
                                        let t = f64::from(xv) * f64::from(wv);
                                        v += t;
                                        mag += t.abs();
                                    }
                                }
                            }
                        }
                        out.push((v, mag));
                    }
                }
            }
        }
    }
    out
}

#[test]
fn phase_split_transposed_convolution_matches_its_definition() {
    if !fast_kernel() {
        eprintln!("no register-blocked kernel on this CPU: nothing to check");
        return;
    }
    let cases = [
        UpGeom {
            n: 1,
            cin: 16,
            cout: 8,
            i: [3, 5, 40],
        },
        UpGeom {
            n: 2,
            cin: 3,
            cout: 5,
            i: [2, 4, 7],
        },
        UpGeom {
            n: 1,
            cin: 4,
            cout: 17,
            i: [1, 1, 1],
        },
    ];
    for (ci, g) in cases.iter().enumerate() {
        let x = values(g.n * g.cin * g.i.iter().product::<usize>(), 1 + ci as u32);
        let w = values(g.cin * g.cout * 27, 50 + ci as u32);
        let b = values(g.cout, 90 + ci as u32);
        let want = reference(g, &x, &w, &b);
        let mut got = vec![f32::NAN; want.len()];
        conv_up_into(g, &x, &w, Some(&b), &mut got, &Rayon);
        for (i, (&v, &(r, mag))) in got.iter().zip(&want).enumerate() {
            let err = (f64::from(v) - r).abs();
            assert!(
                err <= SUM_ORDER_TOL * mag.max(1e-6),
                "case {ci} {g:?} output {i}: {v} vs {r}"
            );
        }
    }
}
