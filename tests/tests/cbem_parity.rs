//! CBEM: the candle forward versus `cbem.onnx` in onnxruntime, and the part of it that
//! candle-onnx can run as a second, pure-Rust oracle.
//!
//! The score must agree to 1e-5 (absolute): the graph is E_LR (a linear warp, continuous in the
//! disparity, and an Abs; with the left-right input a second such warp, an Abs and a Min), about twenty 2-D convolutions and a sigmoid, whose only difference
//! between the backends is summation order; a wrong index, padding or crop shows up as >= 1e-3.
//!
//! candle-onnx 0.11 (`simple_eval`) has no ConvTranspose, no Max and no Mod, supports Pad only in
//! reflect/constant mode and Resize only nearest: the warp, the size padding, the hourglasses and
//! the bilinear upsampling cannot run there. It is the oracle for the stem (both encoders, the
//! sigma scaling, the concatenation and the fusing conv) on inputs that are already a multiple
//! of 8.

use candle_core::{Device, Tensor};
use cbem_core::contract::CBEM_INPUTS as INPUTS;
use cbem_core::contract::CBEM_OUTPUT as OUTPUT;
use cbem_core::contract::CBEM_RIGHT_INPUT;
use cbem_export::{Dim, GraphBuilder};
use cbem_nn::cbem::{build_cbem, CbemConfig, CbemModel};
use cbem_nn::init::seeded_init;
use cbem_tests::{abs_diff, run_onnx, textured_pair};
use cbem_train::batch::plane_tensor;
use std::collections::HashMap;

const TOL: f32 = 1e-5;

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

/// Views with a true shift of 3.4 px, a disparity near it (errors of up to ±4 px so that some
/// samples fall outside the image and between pixels), a sigma of 0.1 to 6 px and a right
/// view's disparity of ±12 px around it (left-right distances on both sides of the cap).
fn inputs(w: usize, h: usize) -> [Tensor; 5] {
    let dev = Device::Cpu;
    let (l, r) = textured_pair(w, h, 3.4);
    let l = plane_tensor(&l, &dev).unwrap();
    let r = plane_tensor(&r, &dev).unwrap();
    let d = (Tensor::rand(-4f32, 4., (1, 1, h, w), &dev).unwrap() + 3.4).unwrap();
    let s = Tensor::rand(0.1f32, 6., (1, 1, h, w), &dev).unwrap();
    let rd = (Tensor::rand(-12f32, 12., (1, 1, h, w), &dev).unwrap() + 3.4).unwrap();
    [l, r, d, s, rd]
}

fn model(preset: &str, seed: u64, lr_input: bool) -> CbemModel {
    let cfg = CbemConfig {
        lr_input,
        ..CbemConfig::preset(preset).unwrap()
    };
    let (vm, m) = build_cbem(&cfg).unwrap();
    seeded_init(&vm, seed).unwrap();
    m
}

#[test]
fn cbem_graph_matches_candle_on_two_sizes() {
    let env = cbem_tests::ort_env();
    for (preset, seed, lr_input) in [("tiny", 3, false), ("small", 4, false), ("tiny", 6, true)] {
        let m = model(preset, seed, lr_input);
        let bytes = cbem_export::encode(&m.to_onnx().unwrap());
        for (w, h) in [(96usize, 64usize), (70, 45)] {
            let ins = inputs(w, h);
            let rd = lr_input.then_some(&ins[4]);
            let want = m.score(&ins[0], &ins[1], &ins[2], &ins[3], rd).unwrap();
            assert_eq!(want.dims(), &[1, 1, h, w]);
            let mut feed: Vec<(&str, &Tensor)> = INPUTS.iter().copied().zip(ins.iter()).collect();
            if let Some(rd) = rd {
                feed.push((CBEM_RIGHT_INPUT, rd));
            }
            let got = run_onnx(env, &bytes, &feed, &[OUTPUT]).unwrap().remove(0);
            let want = flat(&want);
            let (max, mean) = abs_diff(&want, &got);
            let (lo, hi) = want
                .iter()
                .fold((1f32, 0f32), |(a, b), v| (a.min(*v), b.max(*v)));
            eprintln!(
                "cbem {preset} (lr input {lr_input}) {w}x{h}: score max abs diff {max:.2e}, mean {mean:.2e} (scores {lo:.3}..{hi:.3})"
            );
            assert!(hi - lo > 1e-2, "{preset} {w}x{h}: scores barely vary");
            assert!(max <= TOL, "{preset} {w}x{h}: max abs diff {max}");
        }
    }
}

#[test]
fn cbem_stem_matches_candle_onnx() {
    for (seed, lr_input) in [(5, false), (7, true)] {
        let m = model("tiny", seed, lr_input);
        let dev = Device::Cpu;
        let e = Tensor::rand(0f32, 1., (2, 1, 40, 56), &dev).unwrap();
        let s = Tensor::rand(0f32, 8., (2, 1, 40, 56), &dev).unwrap();
        let lr = Tensor::rand(0f32, 16., (2, 1, 40, 56), &dev).unwrap();
        let want = flat(&m.stem(&e, &s, lr_input.then_some(&lr)).unwrap());
        let mut g = GraphBuilder::new("stem");
        let dims: Vec<Dim> = vec![2.into(), 1.into(), 40.into(), 56.into()];
        let ei = g.input("e", &dims);
        let si = g.input("s", &dims);
        let li = lr_input.then(|| g.input("lr", &dims));
        let y = m.emit_stem(&mut g, &ei, &si, li.as_deref()).unwrap();
        g.output(&y, "y", &[2.into(), 8.into(), 20.into(), 28.into()]);
        let proto = g.finish("test");
        let mut feed = HashMap::from([("e".to_string(), e), ("s".to_string(), s)]);
        if lr_input {
            feed.insert("lr".to_string(), lr);
        }
        let out = cbem_export::candle_onnx::simple_eval(&proto, feed).unwrap();
        let got = flat(&out["y"]);
        let (max, mean) = abs_diff(&want, &got);
        eprintln!(
            "cbem stem (lr input {lr_input}) vs candle-onnx: max abs diff {max:.2e}, mean {mean:.2e}"
        );
        assert!(want.iter().any(|v| v.abs() > 1e-2));
        assert!(max <= TOL, "max abs diff {max}");
    }
}
