//! Shapes, weight names and emission of the core model.

use super::*;
use crate::config::ModelConfig;
use candle_core::DType;
use candle_core::{Device, Tensor};
use candle_nn::VarBuilder;
use candle_nn::VarMap;

#[test]
fn forward_keeps_input_size_for_odd_sizes() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let cfg = ModelConfig::preset("tiny").unwrap();
    let m = CoreModel::new(vb, &cfg).unwrap();
    let l = Tensor::rand(0f32, 1., (1, 1, 45, 70), &dev).unwrap();
    let r = Tensor::rand(0f32, 1., (1, 1, 45, 70), &dev).unwrap();
    let o = m.forward(&l, &r).unwrap();
    assert_eq!(o.disp.dims(), &[1, 1, 45, 70]);
    assert_eq!(o.sigma.dims(), &[1, 1, 45, 70]);
    let d: Vec<f32> = o.disp.flatten_all().unwrap().to_vec1().unwrap();
    assert!(d
        .iter()
        .all(|v| v.is_finite() && *v >= -cfg.dmax && *v <= cfg.dmax));
    // every variable is named by its path
    let names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
    assert!(
        names.iter().any(|n| n == "feat.enc0.down.weight"),
        "{names:?}"
    );
}

#[test]
fn cascade_keeps_input_size_and_returns_every_stage() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let cfg = ModelConfig::preset("tiny3").unwrap();
    let m = CoreModel::new(vb, &cfg).unwrap();
    let l = Tensor::rand(0f32, 1., (2, 1, 45, 70), &dev).unwrap();
    let r = Tensor::rand(0f32, 1., (2, 1, 45, 70), &dev).unwrap();
    let o = m.forward(&l, &r).unwrap();
    assert_eq!(o.stages.len(), 3);
    for (st, f) in o.stages.iter().zip([8, 4, 2]) {
        assert_eq!(st.scale, f);
        assert_eq!(st.disp.dims(), &[2, 1, 45, 70]);
        assert_eq!(st.sigma.dims(), &[2, 1, 45, 70]);
    }
    let d: Vec<f32> = o.disp.flatten_all().unwrap().to_vec1().unwrap();
    assert!(d
        .iter()
        .all(|v| v.is_finite() && *v >= -cfg.dmax && *v <= cfg.dmax));
    let names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
    for n in [
        "range2.s",
        "range3.eps",
        "agg3.hg0.up6.weight",
        "feat.gwc2.weight",
    ] {
        assert!(names.iter().any(|x| x == n), "{n} missing: {names:?}");
    }
}

#[test]
fn full_refinement_starts_as_the_identity() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let mut cfg = ModelConfig::preset("tiny3").unwrap();
    cfg.full_refine = Some(4);
    let m = CoreModel::new(vb, &cfg).unwrap();
    crate::init::seeded_init(&vm, 3).unwrap();
    let l = Tensor::rand(0f32, 1., (1, 1, 40, 52), &dev).unwrap();
    let r = Tensor::rand(0f32, 1., (1, 1, 40, 52), &dev).unwrap();
    let o = m.forward(&l, &r).unwrap();
    assert_eq!(o.stages.len(), 4);
    assert_eq!(o.stages[3].scale, 1);
    let diff = (&o.disp - &o.stages[2].disp)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert_eq!(diff, 0.0);
    let names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
    for n in [
        "full.stem.weight",
        "full.hg.down1.weight",
        "full.head.weight",
    ] {
        assert!(names.iter().any(|x| x == n), "{n} missing: {names:?}");
    }
    assert!(ZERO_INIT.iter().all(|z| names.iter().any(|n| n == z)));
}

#[test]
fn single_stage_presets_have_no_refinement_weights() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let cfg = ModelConfig::preset("tiny").unwrap();
    let _m = CoreModel::new(vb, &cfg).unwrap();
    let names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
    assert!(
        names.iter().all(|n| n.starts_with("feat.enc")
            || n.starts_with("agg1.")
            || ["feat.up16", "feat.fuse8", "feat.gwc.", "feat.concat."]
                .iter()
                .any(|p| n.starts_with(p))),
        "{names:?}"
    );
}
