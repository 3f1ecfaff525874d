//! Each op against a direct computation and its ONNX emission against candle-onnx.
use candle_core::Tensor;
use cbem_export::GraphBuilder;

use super::*;
use crate::ops::resize::upsample_dim;
use candle_core::{Device, Var};

/// Largest absolute element of an f32 tensor.
fn max_abs(t: Tensor) -> f32 {
    t.abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// Evaluates `emit_standardize` and `emit_standardize_with` side by side (candle-onnx) with
/// the stats input left at its default or, as an initializer, set to `stats`.
fn eval_standardize_graphs(x: &Tensor, stats: [f32; 3]) -> (Vec<f32>, Vec<f32>) {
    let mut g = GraphBuilder::new("t");
    let dims: Vec<cbem_export::Dim> = vec![1.into(), 1.into(), "H".into(), "W".into()];
    let xi = g.input("x", &dims);
    let st = Tensor::new(&[stats], x.device()).unwrap();
    let si = g
        .input_with_default("stats", &[1.into(), 3.into()], &st)
        .unwrap();
    let old = emit_standardize(&mut g, &xi);
    let new = emit_standardize_with(&mut g, &xi, &si);
    g.output(&old, "old", &dims);
    g.output(&new, "new", &dims);
    let model = g.finish("test");
    let inputs = std::collections::HashMap::from([("x".to_string(), x.clone())]);
    let out = cbem_export::candle_onnx::simple_eval(&model, inputs).unwrap();
    let v = |n: &str| out[n].flatten_all().unwrap().to_vec1::<f32>().unwrap();
    (v("old"), v("new"))
}

#[test]
fn standardize_with_default_stats_is_bit_identical_to_per_image() {
    let dev = Device::Cpu;
    let x = Tensor::rand(0.2f32, 0.5, (1, 1, 19, 23), &dev).unwrap();
    let (old, new) = eval_standardize_graphs(&x, [0.0, 1.0, 0.0]);
    assert_eq!(old, new);
    let c: Vec<f32> = standardize_with(&x, None)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let worst = c
        .iter()
        .zip(&old)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(worst < 1e-5, "candle vs graph {worst}");
}

#[test]
fn standardize_with_given_stats_uses_them() {
    let dev = Device::Cpu;
    let x = Tensor::rand(0f32, 1., (1, 1, 8, 9), &dev).unwrap();
    let (_, new) = eval_standardize_graphs(&x, [0.25, 0.5, 1.0]);
    let want: Vec<f32> = x
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|v| (v - 0.25) / (0.5f32 + 1e-3))
        .collect();
    let c: Vec<f32> = standardize_with(&x, Some((0.25, 0.5)))
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    for ((g, w), c) in new.iter().zip(&want).zip(&c) {
        assert!((g - w).abs() < 1e-6 && (c - w).abs() < 1e-6, "{g} {c} {w}");
    }
}

fn naive_conv3d(
    x: &[f32],
    dims: (usize, usize, usize, usize, usize),
    w: &[f32],
    o: usize,
) -> Vec<f32> {
    let (b, c, d, h, wd) = dims;
    let mut out = vec![0f32; b * o * d * h * wd];
    for bi in 0..b {
        for oi in 0..o {
            for z in 0..d {
                for y in 0..h {
                    for xx in 0..wd {
                        let mut s = 0f32;
                        for ci in 0..c {
                            for kz in 0..3 {
                                for ky in 0..3 {
                                    for kx in 0..3 {
                                        let (zz, yy, xw) = (z + kz, y + ky, xx + kx);
                                        if zz < 1 || yy < 1 || xw < 1 || zz > d || yy > h || xw > wd
                                        {
                                            continue;
                                        }
                                        let iv = x[(((bi * c + ci) * d + zz - 1) * h + yy - 1)
                                            * wd
                                            + xw
                                            - 1];
                                        let wv = w[(((oi * c + ci) * 3 + kz) * 3 + ky) * 3 + kx];
                                        s += iv * wv;
                                    }
                                }
                            }
                        }
                        out[(((bi * o + oi) * d + z) * h + y) * wd + xx] = s;
                    }
                }
            }
        }
    }
    out
}

#[test]
fn conv3d_matches_a_naive_loop() {
    let dev = Device::Cpu;
    let dims = (2, 3, 5, 6, 7);
    let x = Tensor::randn(0f32, 1., (2, 3, 5, 6, 7), &dev).unwrap();
    let w = Tensor::randn(0f32, 1., (4, 3, 3, 3, 3), &dev).unwrap();
    let y = conv3d(&x, &w, None, 1, 1).unwrap();
    assert_eq!(y.dims(), &[2, 4, 5, 6, 7]);
    let want = naive_conv3d(
        &x.flatten_all().unwrap().to_vec1().unwrap(),
        dims,
        &w.flatten_all().unwrap().to_vec1().unwrap(),
        4,
    );
    let got: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
    let max = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    // f32 sums of 81 products of unit normals: 1e-4 absolute is ~1e-6 relative.
    assert!(max < 1e-4, "max abs diff {max}");
}

#[test]
fn conv2d_matches_candle_for_strides_and_odd_sizes() {
    let dev = Device::Cpu;
    for (stride, pad, k, h, w) in [
        (1usize, 1usize, 3usize, 13usize, 17usize),
        (2, 1, 3, 13, 17),
        (2, 1, 3, 16, 12),
        (1, 0, 1, 5, 7),
    ] {
        let x = Tensor::randn(0f32, 1., (2, 5, h, w), &dev).unwrap();
        let wt = Tensor::randn(0f32, 1., (4, 5, k, k), &dev).unwrap();
        let want = x.conv2d(&wt, pad, stride, 1, 1).unwrap();
        let got = conv2d(&x, &wt, None, stride, pad).unwrap();
        assert_eq!(got.dims(), want.dims());
        let diff = max_abs((got - want).unwrap());
        // sums of 45 unit-normal products: 1e-4 absolute is ~1e-6 relative
        assert!(diff < 1e-4, "stride {stride} k {k}: {diff}");
    }
}

#[test]
fn conv2d_gradients_match_finite_differences() {
    let dev = Device::Cpu;
    let x = Var::from_tensor(&Tensor::randn(0f64, 1., (1, 2, 5, 6), &dev).unwrap()).unwrap();
    let w = Var::from_tensor(&Tensor::randn(0f64, 1., (3, 2, 3, 3), &dev).unwrap()).unwrap();
    let target = Tensor::randn(0f64, 1., (1, 3, 3, 3), &dev).unwrap();
    let f = |x: &Tensor, w: &Tensor| {
        conv2d(x, w, None, 2, 1)
            .unwrap()
            .mul(&target)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    };
    let y = conv2d(x.as_tensor(), w.as_tensor(), None, 2, 1)
        .unwrap()
        .mul(&target)
        .unwrap()
        .sum_all()
        .unwrap();
    let g = y.backward().unwrap();
    for (var, other_is_x) in [(&x, false), (&w, true)] {
        let grad: Vec<f64> = g
            .get(var)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let base: Vec<f64> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        for i in [0usize, 7, base.len() - 1] {
            let eps = 1e-6;
            let bump = |e: f64| {
                let mut v = base.clone();
                v[i] += e;
                let t = Tensor::from_vec(v, var.shape(), &dev).unwrap();
                if other_is_x {
                    f(x.as_tensor(), &t)
                } else {
                    f(&t, w.as_tensor())
                }
            };
            let fd = (bump(eps) - bump(-eps)) / (2.0 * eps);
            assert!(
                (fd - grad[i]).abs() < 1e-6 * (1.0 + fd.abs()),
                "fd {fd} vs {}",
                grad[i]
            );
        }
    }
}

#[test]
fn stacked_conv3d_reference_matches_the_kernels() {
    let dev = Device::Cpu;
    let x = Tensor::randn(0f32, 1., (1, 4, 6, 5, 7), &dev).unwrap();
    let w = Tensor::randn(0f32, 1., (3, 4, 3, 3, 3), &dev).unwrap();
    let a = conv3d_stacked(&x, &w, 1).unwrap();
    let b = cbem_kernels::conv3d(&x, &w, None, cbem_kernels::Conv3dParams::new(1, 1)).unwrap();
    let diff = max_abs((a - b).unwrap());
    assert!(diff < 1e-4, "{diff}");
}

#[test]
fn shift_x_moves_content_and_zero_fills() {
    let dev = Device::Cpu;
    let x = Tensor::new(&[[[[1f32, 2., 3., 4.]]]], &dev).unwrap();
    let r: Vec<f32> = shift_x(&x, 1)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert_eq!(r, vec![0., 1., 2., 3.]);
    let l: Vec<f32> = shift_x(&x, -2)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert_eq!(l, vec![3., 4., 0., 0.]);
}

#[test]
fn upsample_matches_known_values_and_has_gradient() {
    let dev = Device::Cpu;
    let v = Var::new(&[[[[0f32, 2.]]]], &dev).unwrap();
    let y = upsample_dim(v.as_tensor(), 3, 2).unwrap();
    let got: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
    // half-pixel: outputs at x = -0.25 (clamped to 0), 0.25, 0.75, 1.25 (clamped to 1)
    assert_eq!(got, vec![0., 0.5, 1.5, 2.]);
    let g = y.sum_all().unwrap().backward().unwrap();
    let gv: Vec<f32> = g.get(&v).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(gv, vec![2., 2.]);
}

#[test]
fn warp_by_true_shift_reconstructs_and_gradient_matches_finite_difference() {
    let dev = Device::Cpu;
    let right: Vec<f32> = (0..16).map(|i| ((i as f32) * 0.7).sin()).collect();
    let r = Tensor::from_vec(right.clone(), (1, 1, 1, 16), &dev).unwrap();
    let d = Var::new(&[[[[2.5f32; 16]]]], &dev).unwrap();
    let (out, mask) = warp_x(&r, d.as_tensor()).unwrap();
    let o: Vec<f32> = out.flatten_all().unwrap().to_vec1().unwrap();
    let m: Vec<f32> = mask.flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(m[2], 0.0);
    assert_eq!(m[3], 1.0);
    let want = 0.5 * (right[7] + right[8]); // x = 10 samples 7.5
    assert!((o[10] - want).abs() < 1e-6);
    // d out[10] / d d[10] = -(r[8] - r[7])
    let loss = out.narrow(3, 10, 1).unwrap().sum_all().unwrap();
    let g = loss.backward().unwrap();
    let gd: Vec<f32> = g.get(&d).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert!((gd[10] + (right[8] - right[7])).abs() < 1e-5, "{}", gd[10]);
}

#[test]
fn soft_argmin_of_a_peaked_cost_is_its_hypothesis() {
    let dev = Device::Cpu;
    let cost = Tensor::new(&[50f32, 0., 50., 50.], &dev)
        .unwrap()
        .reshape((1, 4, 1, 1))
        .unwrap();
    let hyps = Tensor::new(&[-2f32, -1., 0., 1.], &dev).unwrap();
    let (d, s) = soft_argmin(&cost, &hyps).unwrap();
    let d: f32 = d.flatten_all().unwrap().to_vec1::<f32>().unwrap()[0];
    let s: f32 = s.flatten_all().unwrap().to_vec1::<f32>().unwrap()[0];
    assert!((d + 1.0).abs() < 1e-5);
    assert!(s < 1e-2);
}

/// Central finite differences of a scalar function of one f64 tensor at a few entries,
/// against the autograd gradient.
fn fd_check(x: &Tensor, f: impl Fn(&Tensor) -> Tensor, entries: &[usize]) {
    let var = Var::from_tensor(x).unwrap();
    let g = f(var.as_tensor()).backward().unwrap();
    let grad: Vec<f64> = g
        .get(&var)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let base: Vec<f64> = x.flatten_all().unwrap().to_vec1().unwrap();
    for &i in entries {
        let e = 1e-6;
        let at = |delta: f64| {
            let mut v = base.clone();
            v[i] += delta;
            let t = Tensor::from_vec(v, x.shape(), x.device()).unwrap();
            f(&t).to_scalar::<f64>().unwrap()
        };
        let fd = (at(e) - at(-e)) / (2.0 * e);
        assert!(
            (fd - grad[i]).abs() < 1e-6 * (1.0 + fd.abs()),
            "entry {i}: fd {fd} vs autograd {}",
            grad[i]
        );
    }
}

#[test]
fn feature_warp_gradients_match_finite_differences() {
    let dev = Device::Cpu;
    let f = Tensor::randn(0f64, 1., (1, 3, 2, 9), &dev).unwrap();
    // fractional hypotheses away from integers, some reaching outside the image
    let d = (Tensor::rand(-3f64, 10., (1, 4, 2, 9), &dev)
        .unwrap()
        .floor()
        .unwrap()
        + 0.37)
        .unwrap();
    let target = Tensor::randn(0f64, 1., (1, 3, 4, 2, 9), &dev).unwrap();
    let loss = |out: Tensor| out.mul(&target).unwrap().sum_all().unwrap();
    fd_check(
        &d,
        |t| loss(warp_features(&f, t).unwrap()),
        &[0, 5, 17, 40, 71],
    );
    fd_check(&f, |t| loss(warp_features(t, &d).unwrap()), &[0, 8, 20, 53]);
}

#[test]
fn warp_features_matches_the_image_warp_per_hypothesis() {
    let dev = Device::Cpu;
    let f = Tensor::randn(0f32, 1., (2, 3, 4, 11), &dev).unwrap();
    let d = Tensor::rand(-2f32, 6., (2, 1, 4, 11), &dev).unwrap();
    let a = warp_features(&f, &d).unwrap().squeeze(2).unwrap();
    let (b, inside) = warp_x(&f, &d).unwrap();
    // warp_x clamps at the border, warp_features zero-pads: compare inside the image
    let diff = max_abs((a - b).unwrap().broadcast_mul(&inside).unwrap());
    assert!(diff < 1e-6, "{diff}");
}

#[test]
fn bilinear_upsampling_gradient_matches_finite_differences() {
    let dev = Device::Cpu;
    let x = Tensor::randn(0f64, 1., (1, 2, 3, 5), &dev).unwrap();
    let target = Tensor::randn(0f64, 1., (1, 2, 12, 20), &dev).unwrap();
    fd_check(
        &x,
        |t| {
            upsample_bilinear(t, 4)
                .unwrap()
                .mul(&target)
                .unwrap()
                .sum_all()
                .unwrap()
        },
        &[0, 4, 7, 14, 29],
    );
}

#[test]
fn hypotheses_are_ordered_inside_the_range_and_differentiable_in_s_and_eps() {
    let dev = Device::Cpu;
    let d = Tensor::new(&[[[[0.5f64, -3.9], [3.0, 1.0]]]], &dev).unwrap();
    let sigma = Tensor::new(&[[[[2.0f64, 0.1], [1.5, 3.0]]]], &dev).unwrap();
    let n = 6;
    let lim = 8.0f32;
    let zero = Tensor::new(&[0f64], &dev).unwrap();
    let h = refine_hypotheses(&d, &sigma, &zero, &zero, n, lim, 0).unwrap();
    assert_eq!(h.dims(), &[1, n, 4, 4]);
    let v: Vec<f64> = h.flatten_all().unwrap().to_vec1().unwrap();
    for p in 0..16 {
        let col: Vec<f64> = (0..n).map(|k| v[k * 16 + p]).collect();
        assert!(col.windows(2).all(|w| w[1] >= w[0] + 1.0 - 1e-6), "{col:?}");
        assert!(col.iter().all(|x| x.abs() <= lim as f64 + 1e-9), "{col:?}");
    }
    // s and eps reach the hypotheses wherever the range is wider than n - 1 px
    let target = Tensor::randn(0f64, 1., (1, n, 4, 4), &dev).unwrap();
    let s0 = Tensor::new(&[0.2f64], &dev).unwrap();
    let e0 = Tensor::new(&[0.1f64], &dev).unwrap();
    let f = |s: &Tensor, e: &Tensor| {
        refine_hypotheses(&d, &sigma, s, e, n, lim, 0)
            .unwrap()
            .mul(&target)
            .unwrap()
            .sum_all()
            .unwrap()
    };
    fd_check(&s0, |t| f(t, &e0), &[0]);
    fd_check(&e0, |t| f(&s0, t), &[0]);
    let sv = Var::from_tensor(&s0).unwrap();
    let g = f(sv.as_tensor(), &e0).backward().unwrap();
    let gs = g.get(&sv).unwrap().to_vec1::<f64>().unwrap()[0];
    assert!(gs.abs() > 1e-3, "{gs}");
}

#[test]
fn pooled_hypotheses_cover_the_neighbours_ranges() {
    // one tall pixel in a flat field: with pool 1 its neighbours' ranges reach up to it, the
    // pixels two coarse pixels away keep their own range
    let dev = Device::Cpu;
    let mut dv = vec![0f64; 25];
    dv[12] = 6.0;
    let d = Tensor::from_vec(dv, (1, 1, 5, 5), &dev).unwrap();
    let sigma = Tensor::full(0.5f64, (1, 1, 5, 5), &dev).unwrap();
    let zero = Tensor::new(&[0f64], &dev).unwrap();
    let n = 4;
    let own = refine_hypotheses(&d, &sigma, &zero, &zero, n, 32.0, 0).unwrap();
    let pooled = refine_hypotheses(&d, &sigma, &zero, &zero, n, 32.0, 1).unwrap();
    let top = |h: &Tensor, y: usize, x: usize| -> f64 {
        h.narrow(1, n - 1, 1)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap()[y * 10 + x]
    };
    let bottom = |h: &Tensor, y: usize, x: usize| -> f64 {
        h.narrow(1, 0, 1)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap()[y * 10 + x]
    };
    // fine pixel (4, 3) interpolates coarse rows 1-2 and columns 1-2: the tall pixel and three
    // neighbours, all of which reach its height once pooled
    assert!(top(&own, 4, 3) < 4.0, "{}", top(&own, 4, 3));
    assert!(top(&pooled, 4, 3) >= 12.0, "{}", top(&pooled, 4, 3));
    // the tall pixel's own range now also reaches down to the ground
    assert!(bottom(&pooled, 5, 5) <= 1.0, "{}", bottom(&pooled, 5, 5));
    // fine pixel (0, 0) (coarse (0, 0)) is two coarse pixels away: unchanged
    assert_eq!(top(&own, 0, 0), top(&pooled, 0, 0));
}
