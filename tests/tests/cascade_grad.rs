//! The learnable range scalars s and eps of the refinement stages get gradients through the
//! float hypotheses and move under training (CFNet issue 21 is the failure this guards), and the
//! single-stage preset's loss is untouched by the cascade's loss code.

use candle_core::{Device, Tensor};
use candle_nn::Optimizer;
use cbem_nn::config::ModelConfig;
use cbem_nn::init::{named_vars, seeded_init};
use cbem_tests::textured_pair;
use cbem_train::batch::plane_tensor;
use cbem_train::config::TrainConfig;
use cbem_train::core_training::{build_model, forward_loss};
use cbem_train::optim::{Adam, AdamConfig};

fn pair(w: usize, h: usize, shift: f32) -> (Tensor, Tensor) {
    let dev = Device::Cpu;
    let (l, r) = textured_pair(w, h, shift);
    (
        plane_tensor(&l, &dev).unwrap(),
        plane_tensor(&r, &dev).unwrap(),
    )
}

#[test]
fn range_scalars_get_gradients_and_move() {
    let mc = ModelConfig::preset("tiny3").unwrap();
    let tc = TrainConfig::preset("tiny3").unwrap();
    let (vm, model) = build_model(&mc).unwrap();
    seeded_init(&vm, 5).unwrap();
    let (l, r) = pair(64, 64, 3.0);
    let names = ["range2.s", "range2.eps", "range3.s", "range3.eps"];
    let vars: Vec<_> = named_vars(&vm)
        .into_iter()
        .filter(|(n, _)| names.contains(&n.as_str()))
        .collect();
    assert_eq!(vars.len(), 4);
    let (_, parts) = forward_loss(&model, &l, &r, &tc.loss).unwrap();
    let grads = parts.total.backward().unwrap();
    for (n, v) in &vars {
        let g = grads.get(v).expect("gradient").to_vec1::<f32>().unwrap()[0];
        eprintln!("d loss / d {n} = {g:.3e}");
        assert!(g.is_finite() && g.abs() > 1e-7, "{n}: gradient {g}");
    }
    let cfg = AdamConfig {
        lr: 1e-2,
        ..AdamConfig::default()
    };
    let mut adam = Adam::named(named_vars(&vm), cfg).unwrap();
    for step in 0..3 {
        let (l, r) = pair(64, 64, 2.0 + step as f32);
        let (_, parts) = forward_loss(&model, &l, &r, &tc.loss).unwrap();
        adam.backward_step(&parts.total).unwrap();
    }
    for (n, v) in &vars {
        let x = v.as_tensor().to_vec1::<f32>().unwrap()[0];
        eprintln!("{n} after 3 steps: {x:.4}");
        // Adam moves every parameter with a gradient by about lr per step
        assert!(x.abs() > 1e-3, "{n} did not move: {x}");
    }
}

#[test]
fn single_stage_loss_is_the_original_loss() {
    let mc = ModelConfig::preset("tiny").unwrap();
    let tc = TrainConfig::preset("tiny").unwrap();
    assert_eq!(tc.loss.w_census, 0.0);
    assert!(!tc.loss.occlusion);
    let (vm, model) = build_model(&mc).unwrap();
    seeded_init(&vm, 6).unwrap();
    let (l, r) = pair(64, 64, 3.0);
    let (out, parts) = forward_loss(&model, &l, &r, &tc.loss).unwrap();
    let want = cbem_nn::loss::unsupervised(&l, &r, &out.disp, &tc.loss, mc.dmax).unwrap();
    assert_eq!(
        parts.total.to_scalar::<f32>().unwrap(),
        want.total.to_scalar::<f32>().unwrap()
    );
}
