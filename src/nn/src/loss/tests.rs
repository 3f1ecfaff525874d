//! Each loss term against a direct computation, and their gradients.

use super::*;
use candle_core::{Device, Tensor, Var};

fn textured(w: usize, h: usize, phase: f32) -> Vec<f32> {
    (0..h * w)
        .map(|i| {
            let (x, y) = ((i % w) as f32 + phase, (i / w) as f32);
            0.5 + 0.25 * (0.9 * x).sin() * (0.4 * y).cos() + 0.2 * (0.23 * x + 0.61 * y).sin()
        })
        .collect()
}

#[test]
fn smooth_l1_is_quadratic_then_linear_with_matching_gradient() {
    let dev = Device::Cpu;
    let x = candle_core::Var::new(&[-3f32, -0.5, 0.0, 0.4, 1.0, 2.5], &dev).unwrap();
    let y = smooth_l1(x.as_tensor()).unwrap();
    let v: Vec<f32> = y.to_vec1().unwrap();
    let want = [2.5f32, 0.125, 0.0, 0.08, 0.5, 2.0];
    for (a, b) in v.iter().zip(want) {
        assert!((a - b).abs() < 1e-6, "{v:?}");
    }
    let g = y.sum_all().unwrap().backward().unwrap();
    let g: Vec<f32> = g.get(&x).unwrap().to_vec1().unwrap();
    // d/dx: sign(x) beyond 1, x inside
    let want = [-1f32, -0.5, 0.0, 0.4, 1.0, 1.0];
    for (a, b) in g.iter().zip(want) {
        assert!((a - b).abs() < 1e-6, "{g:?}");
    }
}

#[test]
fn dssim_is_zero_for_identical_images_and_grows_with_misalignment() {
    let dev = Device::Cpu;
    let a = Tensor::from_vec(textured(32, 16, 0.0), (1, 1, 16, 32), &dev).unwrap();
    let b = Tensor::from_vec(textured(32, 16, 1.5), (1, 1, 16, 32), &dev).unwrap();
    let same = dssim(&a, &a)
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(same < 1e-5, "{same}");
    let diff = dssim(&a, &b)
        .unwrap()
        .mean_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(diff > 0.05, "{diff}");
}

#[test]
fn appearance_loss_is_lowest_at_the_true_disparity() {
    let dev = Device::Cpu;
    // 8 px: an integer shift at every pyramid level (1, 1/2, 1/4, 1/8), so the true
    // disparity reconstructs exactly away from the borders
    let (w, h) = (96, 32);
    // right(x) = f(x + 8), left(x) = f(x) = right(x - 8): true disparity +8
    let left = Tensor::from_vec(textured(w, h, 0.0), (1, 1, h, w), &dev).unwrap();
    let right = Tensor::from_vec(textured(w, h, 8.0), (1, 1, h, w), &dev).unwrap();
    let cfg = LossConfig {
        w_sm: 0.0,
        ..Default::default()
    };
    let at = |d: f32| {
        let disp = Tensor::full(d, (1, 1, h, w), &dev).unwrap();
        unsupervised(&left, &right, &disp, &cfg, 32.0)
            .unwrap()
            .appearance
    };
    let best = at(8.0);
    // only the SSIM windows touching the masked border see clamped samples
    assert!(best < 0.01, "{best}");
    for d in [0.0, 4.0, 6.0, 10.0, 12.0, -8.0] {
        assert!(at(d) > best + 0.02, "d={d}: {} vs {best}", at(d));
    }
    assert!(at(6.0) < at(2.0), "misalignment must grow the loss");
}

#[test]
fn smoothness_is_zero_for_constant_disparity_of_either_sign() {
    let dev = Device::Cpu;
    let img = Tensor::from_vec(textured(16, 8, 0.0), (1, 1, 8, 16), &dev).unwrap();
    for d in [-5.0f32, 7.0] {
        let disp = Tensor::full(d, (1, 1, 8, 16), &dev).unwrap();
        let s = smoothness(&disp, &img, 32.0, 10.0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(s.abs() < 1e-7);
    }
}

#[test]
fn dssim_gradient_matches_finite_difference() {
    let dev = Device::Cpu;
    let a: Vec<f32> = textured(8, 6, 0.0);
    let b: Vec<f32> = textured(8, 6, 0.7);
    let at = Tensor::from_vec(a.clone(), (1, 1, 6, 8), &dev)
        .unwrap()
        .to_dtype(candle_core::DType::F64)
        .unwrap();
    let bv = Var::from_tensor(
        &Tensor::from_vec(b.clone(), (1, 1, 6, 8), &dev)
            .unwrap()
            .to_dtype(candle_core::DType::F64)
            .unwrap(),
    )
    .unwrap();
    let loss = dssim(&at, bv.as_tensor()).unwrap().sum_all().unwrap();
    let g = loss.backward().unwrap();
    let grad: Vec<f64> = g
        .get(&bv)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let eval = |v: &[f64]| {
        let t = Tensor::from_vec(v.to_vec(), (1, 1, 6, 8), &dev).unwrap();
        dssim(&at, &t)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    };
    let base: Vec<f64> = b.iter().map(|&v| v as f64).collect();
    for i in [0usize, 9, 20, 47] {
        let eps = 1e-6;
        let mut p = base.clone();
        p[i] += eps;
        let mut m = base.clone();
        m[i] -= eps;
        let fd = (eval(&p) - eval(&m)) / (2.0 * eps);
        assert!(
            (fd - grad[i]).abs() < 1e-6 * (1.0 + fd.abs()),
            "i={i}: fd {fd} vs {}",
            grad[i]
        );
    }
}

fn shifted_pair(w: usize, h: usize, shift: f32) -> (Tensor, Tensor) {
    let dev = Device::Cpu;
    // right(x) = f(x + shift), left(x) = f(x) = right(x - shift)
    let l = Tensor::from_vec(textured(w, h, 0.0), (1, 1, h, w), &dev).unwrap();
    let r = Tensor::from_vec(textured(w, h, shift), (1, 1, h, w), &dev).unwrap();
    (l, r)
}

fn census_at(l: &Tensor, r: &Tensor, d: f32) -> f32 {
    let disp = Tensor::full(d, l.dims4().unwrap(), l.device()).unwrap();
    census_term(l, r, &disp, None)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

#[test]
fn census_is_zero_at_the_true_disparity_and_grows_with_misalignment() {
    let (l, r) = shifted_pair(48, 24, 3.0);
    let best = census_at(&l, &r, 3.0);
    // the Charbonnier's floor (0 + 0.001^2)^0.45 = 0.002 is the "zero" of this penalty
    assert!(best < 2.1e-3, "{best}");
    let mut prev = best;
    for d in [2.5f32, 2.0, 1.0, 0.0] {
        let v = census_at(&l, &r, d);
        assert!(v > prev, "d={d}: {v} vs {prev}");
        prev = v;
    }
    assert!(census_at(&l, &r, 5.0) > best + 0.5);
}

#[test]
fn census_ignores_gain_and_offset_of_one_view() {
    let (l, r) = shifted_pair(48, 24, 3.0);
    let r2 = ((&r * 0.55).unwrap() + 0.3).unwrap();
    for d in [3.0f32, 1.0, -2.0] {
        let a = census_at(&l, &r, d);
        let b = census_at(&l, &r2, d);
        // standardisation divides by (std + 1e-3): exact up to that regulariser
        assert!((a - b).abs() <= 1e-2 * a.max(1e-2), "d={d}: {a} vs {b}");
    }
}

#[test]
fn occlusion_mask_keeps_consistent_pixels_only() {
    let dev = Device::Cpu;
    let dl = Tensor::full(2f32, (1, 1, 4, 16), &dev).unwrap();
    let dr = Tensor::full(2f32, (1, 1, 4, 16), &dev).unwrap();
    let m: Vec<f32> = occlusion_mask(&dl, &dr, 1.0)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    // x - 2 < 0 falls outside the right image for x = 0, 1
    assert_eq!(&m[..4], &[0., 0., 1., 1.]);
    assert!(m[2..16].iter().all(|&v| v == 1.0));
    let dr_bad = Tensor::full(4f32, (1, 1, 4, 16), &dev).unwrap();
    let s = occlusion_mask(&dl, &dr_bad, 1.0)
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert_eq!(s, 0.0);
    // the same gap passes a looser threshold (4 < 5)
    let s = occlusion_mask(&dl, &dr_bad, 5.0)
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(s > 0.0);
}

#[test]
fn census_gradient_matches_finite_difference() {
    let dev = Device::Cpu;
    let (w, h) = (10, 9);
    let a = Tensor::from_vec(textured(w, h, 0.0), (1, 1, h, w), &dev)
        .unwrap()
        .to_dtype(candle_core::DType::F64)
        .unwrap();
    let a = (a * 255.0).unwrap();
    let base: Vec<f64> = textured(w, h, 0.9)
        .iter()
        .map(|&v| v as f64 * 255.0)
        .collect();
    let bv =
        Var::from_tensor(&Tensor::from_vec(base.clone(), (1, 1, h, w), &dev).unwrap()).unwrap();
    let eval = |t: &Tensor| census_penalty(&a, t).unwrap().sum_all().unwrap();
    let g = eval(bv.as_tensor()).backward().unwrap();
    let grad: Vec<f64> = g
        .get(&bv)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    for i in [0usize, 13, 44, 89] {
        let e = 1e-5;
        let at = |delta: f64| {
            let mut v = base.clone();
            v[i] += delta;
            let t = Tensor::from_vec(v, (1, 1, h, w), &dev).unwrap();
            eval(&t).to_scalar::<f64>().unwrap()
        };
        let fd = (at(e) - at(-e)) / (2.0 * e);
        assert!(
            (fd - grad[i]).abs() < 1e-5 * (1.0 + fd.abs()),
            "i={i}: fd {fd} vs {}",
            grad[i]
        );
    }
}
