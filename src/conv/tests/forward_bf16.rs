//! `conv_fwd_bf16_into` (the runner's reduced-precision option) against a direct f64
//! convolution of the same operands rounded to bf16: products of two bf16 values are exact in
//! f32, so the kernel may only differ by its f32 summation order. Skipped (with a message) on
//! CPUs without AVX-512 BF16, where the runner never picks this path.

use cbem_conv::{bf16_kernel, conv_fwd_bf16_into, from_bf16, to_bf16, Geom, Rayon};

mod common;
use common::values;

/// Bound on |got - want| relative to the sum of |terms| (bias included): an f32 sum of K
/// terms is off by at most K * 2^-24 of that sum, and the largest K here is 17 x 27 = 459
/// (459 x 6e-8 = 2.7e-5).
const SUM_ORDER_TOL: f64 = 3e-5;

fn geom(n: usize, (cin, cout, groups): (usize, usize, usize), i: [usize; 3], p: usize) -> Geom {
    Geom {
        n,
        cin,
        cout,
        groups,
        i,
        o: i.map(|v| v + 2 * p - 2),
        k: [3; 3],
        s: [1; 3],
        p: [p; 3],
    }
}

/// Direct convolution in f64 of bf16-rounded operands: (value, sum of |terms|) per output.
fn reference(g: &Geom, x: &[f32], w: &[f32], b: Option<&[f32]>) -> Vec<(f64, f64)> {
    let r = |v: f32| f64::from(from_bf16(to_bf16(v)));
    let ([id, ih, iw], [od, oh, ow]) = (g.i, g.o);
    let (cin_g, cout_g) = (g.cin_g(), g.cout_g());
    let mut out = Vec::with_capacity(g.n * g.cout * g.osz());
    for n in 0..g.n {
        for co in 0..g.cout {
            let gi = co / cout_g;
            for (z, y, xo) in
                (0..od).flat_map(|z| (0..oh).flat_map(move |y| (0..ow).map(move |x| (z, y, x))))
            {
                let bias = b.map_or(0.0, |b| f64::from(b[co]));
                let (mut v, mut mag) = (bias, bias.abs());
                for ci in 0..cin_g {
                    let c = gi * cin_g + ci;
                    for t in 0..27 {
                        let (kz, ky, kx) = (t / 9, (t / 3) % 3, t % 3);
                        let (zi, yi, xi) = (z + kz, y + ky, xo + kx);
                        let p = g.p[0];
                        if zi < p
                            || yi < p
                            || xi < p
                            || zi - p >= id
                            || yi - p >= ih
                            || xi - p >= iw
                        {
                            continue;
                        }
                        let xv =
                            r(x[(((n * g.cin + c) * id + zi - p) * ih + yi - p) * iw + xi - p]);
                        let term = xv * r(w[(co * cin_g + ci) * 27 + t]);
                        v += term;
                        mag += term.abs();
                    }
                }
                out.push((v, mag));
            }
        }
    }
    out
}

#[test]
fn bf16_rounding_is_nearest_even_with_subnormals_flushed() {
    assert_eq!(to_bf16(1.0), 0x3f80);
    assert_eq!(
        to_bf16(1.0 + 2f32.powi(-8)),
        0x3f80,
        "a tie rounds to the even 1.0"
    );
    assert_eq!(
        to_bf16(1.0 + 3.0 * 2f32.powi(-8)),
        0x3f82,
        "a tie rounds up to even"
    );
    assert_eq!(to_bf16(-2.0), 0xc000);
    assert_eq!(to_bf16(f32::from_bits(1)), 0, "a subnormal flushes to zero");
    assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
}

#[test]
fn bf16_forward_matches_the_rounded_operands_up_to_summation_order() {
    if !bf16_kernel() {
        eprintln!("no AVX-512 BF16 kernel on this CPU: nothing to check");
        return;
    }
    let cases = [
        geom(1, (17, 8, 1), [8, 20, 70], 1),
        geom(2, (5, 7, 1), [3, 9, 11], 1),
        geom(1, (8, 6, 2), [4, 33, 20], 1),
        geom(1, (4, 3, 1), [5, 6, 7], 0),
        geom(1, (16, 16, 1), [4, 5, 300], 1),
    ];
    for (ci, g) in cases.iter().enumerate() {
        let x = values(g.n * g.cin * g.isz(), 1 + ci as u32);
        let w = values(g.cout * g.cin_g() * g.kvol(), 100 + ci as u32);
        let b = values(g.cout, 200 + ci as u32);
        for (bias, leaky) in [
            (Some(&b[..]), None),
            (None, Some(0.1f32)),
            (Some(&b[..]), Some(0.0)),
        ] {
            let want = reference(g, &x, &w, bias);
            let mut got = vec![f32::NAN; want.len()];
            conv_fwd_bf16_into(g, &x, &w, bias, &mut got, &Rayon, leaky);
            for (i, (&v, &(r, mag))) in got.iter().zip(&want).enumerate() {
                let r = match leaky {
                    Some(a) if r < 0.0 => r * f64::from(a),
                    _ => r,
                };
                let err = (f64::from(v) - r).abs();
                assert!(
                    err <= SUM_ORDER_TOL * mag.max(1e-6),
                    "case {ci} {g:?} output {i}: {v} vs {r} (sum of |terms| {mag})"
                );
            }
        }
    }
}
