//! The cascade's new layers and the whole three-stage graph: candle versus onnxruntime.
//!
//! Single layers must agree to 1e-5 (absolute): each is a handful of f32 operations whose only
//! difference between the backends is summation order (~1e-7 relative on values of order 1-10).
//! The whole cascade gets the stage-1 tolerance of `parity.rs`, 1e-4 px: the refinement stages
//! feed the previous estimate into the hypotheses, which the warping and a softmax amplify, but
//! every op along the way is continuous (the floor of the linear warp included), so differences
//! stay at the 1e-5 level while a wrong index, sign or padding shows up as >= 1e-2 px.

use candle_core::Module;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use cbem_core::plane::Plane;
use cbem_export::{Dim, GraphBuilder};
use cbem_nn::config::{ModelConfig, RefineConfig};
use cbem_nn::init::seeded_init;
use cbem_nn::layers::{hourglass3d, Emit};
use cbem_nn::model::{CoreModel, CoreOutput, RefineAggregation};
use cbem_nn::ops;
use cbem_runner::ort::{Conv3dKernel, Engine};

/// These are golden tests of the exported graphs against onnxruntime's own operators, so its
/// Conv runs the 3-D convolutions here, not the runner's kernel (which `shipped.rs` checks
/// against it).
const ONNXRUNTIME_CONV: Conv3dKernel = Conv3dKernel::Onnxruntime;
use cbem_tests::{abs_diff, run_onnx, textured_pair, write_untrained_run};
use cbem_train::batch::{plane_tensor, tensor_plane};
use cbem_train::core_training::load_run;

const LAYER_TOL: f32 = 1e-5;
const CASCADE_TOL: f32 = 1e-4;

/// The candle cascade on one pair of planes.
fn candle_forward(model: &CoreModel, l: &Plane, r: &Plane) -> CoreOutput {
    let dev = Device::Cpu;
    let (lt, rt) = (
        plane_tensor(l, &dev).unwrap(),
        plane_tensor(r, &dev).unwrap(),
    );
    model.forward(&lt, &rt).unwrap()
}

fn dims_of(t: &Tensor) -> Vec<Dim> {
    t.dims().iter().map(|&d| Dim::Fixed(d as i64)).collect()
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

/// Builds a graph with `ins` as inputs, lets `body` emit the layer, runs it and compares.
fn check_layer(
    env: &ort::environment::Environment,
    what: &str,
    ins: &[(&str, &Tensor)],
    want: &Tensor,
    body: impl FnOnce(&mut GraphBuilder, &[String]) -> String,
) {
    let mut g = GraphBuilder::new(what);
    let names: Vec<String> = ins.iter().map(|(n, t)| g.input(n, &dims_of(t))).collect();
    let y = body(&mut g, &names);
    g.output(&y, "y", &dims_of(want));
    let bytes = cbem_export::encode(&g.finish("test"));
    let got = run_onnx(env, &bytes, ins, &["y"]).unwrap().remove(0);
    let w = flat(want);
    let (max, mean) = abs_diff(&w, &got);
    let scale = w.iter().fold(0f32, |a, v| a.max(v.abs()));
    eprintln!("{what}: max {max:.2e} mean {mean:.2e} (values up to {scale:.2})");
    assert!(scale > 1e-3, "{what}: trivial output");
    assert!(max <= LAYER_TOL, "{what}: max abs diff {max}");
}

#[test]
fn new_layers_match_onnxruntime() {
    let env = cbem_tests::ort_env();
    let dev = Device::Cpu;
    // feature warp: hypotheses spanning well outside the image on both sides
    let f = Tensor::randn(0f32, 1., (2, 5, 6, 13), &dev).unwrap();
    let d = Tensor::rand(-4f32, 17., (2, 4, 6, 13), &dev).unwrap();
    let want = ops::warp_features(&f, &d).unwrap();
    check_layer(
        env,
        "warp_features",
        &[("f", &f), ("d", &d)],
        &want,
        |g, n| ops::emit_warp_features(g, &n[0], &n[1], 5, 4),
    );

    // hypotheses: s and eps away from 0, a small lim so that widening, shift and clamp all act
    let dp = Tensor::rand(-5f32, 5., (2, 1, 4, 6), &dev).unwrap();
    let sp = Tensor::rand(0.01f32, 3., (2, 1, 4, 6), &dev).unwrap();
    let s = Tensor::new(&[0.3f32], &dev).unwrap();
    let eps = Tensor::new(&[-0.2f32], &dev).unwrap();
    // (pool 1 and 2: the neighbourhood spread of the range, with its edge handling)
    for pool in [0, 1, 2] {
        let want = ops::refine_hypotheses(&dp, &sp, &s, &eps, 6, 8.0, pool).unwrap();
        check_layer(
            env,
            &format!("refine_hypotheses pool {pool}"),
            &[("d", &dp), ("sigma", &sp), ("s", &s), ("eps", &eps)],
            &want,
            |g, n| ops::emit_refine_hypotheses(g, &n[0], &n[1], &n[2], &n[3], 6, 8.0, pool),
        );
    }

    // soft-argmin over per-pixel hypotheses
    let cost = Tensor::randn(0f32, 3., (2, 6, 5, 7), &dev).unwrap();
    let hy = Tensor::rand(-10f32, 10., (2, 6, 5, 7), &dev).unwrap();
    let (wd, ws) = ops::soft_argmin_pixel(&cost, &hy).unwrap();
    let both = Tensor::cat(&[&wd, &ws], 1).unwrap();
    check_layer(
        env,
        "soft_argmin_pixel",
        &[("c", &cost), ("h", &hy)],
        &both,
        |g, n| {
            let (a, b) = ops::emit_soft_argmin_pixel(g, &n[0], &n[1]);
            g.concat(&[&a, &b], 1)
        },
    );

    // group correlation over hypotheses
    let l = Tensor::randn(0f32, 1., (1, 8, 1, 4, 6), &dev).unwrap();
    let r = Tensor::randn(0f32, 1., (1, 8, 5, 4, 6), &dev).unwrap();
    let want = ops::group_corr5(&l, &r, 4).unwrap();
    check_layer(
        env,
        "group_corr5",
        &[("l", &l), ("r", &r)],
        &want,
        |g, n| ops::emit_group_corr5(g, &n[0], &n[1], 8, 4),
    );

    // hourglass (stride-2 conv3d, transposed conv3d, skips)
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let hg = hourglass3d(vb.pp("hg"), 4).unwrap();
    seeded_init(&vm, 3).unwrap();
    let x = Tensor::randn(0f32, 1., (1, 4, 8, 8, 12), &dev).unwrap();
    let want = hg.forward(&x).unwrap();
    check_layer(env, "hourglass", &[("x", &x)], &want, |g, n| {
        hg.emit(g, &n[0]).unwrap()
    });

    // refinement aggregation with D = 6 (padded to 8 around the hourglass)
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let rc = RefineConfig {
        hypotheses: 6,
        gwc_channels: 8,
        groups: 4,
        concat_channels: 2,
        agg_channels: 4,
        hourglasses: 1,
        range_pool: 0,
    };
    let agg = RefineAggregation::new(vb.pp("agg2"), 9, &rc).unwrap();
    seeded_init(&vm, 4).unwrap();
    let v = Tensor::randn(0f32, 1., (1, 9, 6, 8, 12), &dev).unwrap();
    let want = agg.forward(&v).unwrap();
    check_layer(env, "refine_aggregation", &[("v", &v)], &want, |g, n| {
        agg.emit(g, &n[0], 6).unwrap()
    });
}

#[test]
fn exported_cascade_matches_candle_on_two_sizes() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let out = tmp.path().join("model");
    write_untrained_run(&run, "tiny3", 12).unwrap();
    cbem_train::export::export_run(&run, &out, "tiny3").unwrap();
    let (rc, _, model) = load_run(&run).unwrap();
    assert_eq!(rc.model, ModelConfig::preset("tiny3").unwrap());
    let env = cbem_tests::ort_env();
    let mut engine = Engine::load_with(env, &out, 2, ONNXRUNTIME_CONV).unwrap();
    for (w, h, shift) in [(96usize, 64usize, 5.0f32), (77, 45, -6.0)] {
        let (l, r) = textured_pair(w, h, shift);
        let o = candle_forward(&model, &l, &r);
        let cd = tensor_plane(&o.disp).unwrap().data;
        let cs = tensor_plane(&o.sigma).unwrap().data;
        let (od, os) = engine.run(&l, &r).unwrap();
        assert_eq!((od.width, od.height), (w, h));
        let (dmax, dmean) = abs_diff(&cd, &od.data);
        let (smax, smean) = abs_diff(&cs, &os.data);
        eprintln!("cascade {w}x{h}: disparity max {dmax:.2e} mean {dmean:.2e}; sigma max {smax:.2e} mean {smean:.2e}");
        assert!(
            dmax <= CASCADE_TOL,
            "{w}x{h}: disparity max abs diff {dmax}"
        );
        assert!(smax <= CASCADE_TOL, "{w}x{h}: sigma max abs diff {smax}");
    }
}

/// A run configuration of the tiny cascade's schedule around `model` and its weights, seeded.
fn seeded_tiny3_run(
    model: ModelConfig,
    seed: u64,
) -> (cbem_train::core_training::RunConfig, candle_nn::VarMap) {
    use cbem_train::config::TrainConfig;
    use cbem_train::core_training::{build_model, RunConfig};
    let rc = RunConfig {
        model,
        train: TrainConfig::preset("tiny3").unwrap(),
        data: "none".into(),
        format: "us3d".into(),
    };
    let (vm, _) = build_model(&rc.model).unwrap();
    seeded_init(&vm, seed).unwrap();
    (rc, vm)
}

/// The full-resolution refinement on top of the tiny cascade, with its zero-initialised head set to
/// random weights so that it changes the output: the exported graph must still match candle to
/// the cascade tolerance, and the refinement must move the disparity (else the test is vacuous).
#[test]
fn exported_cascade_with_full_refinement_matches_candle() {
    use cbem_nn::init::named_vars;
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let out = tmp.path().join("model");
    let mut model_cfg = ModelConfig::preset("tiny3").unwrap();
    model_cfg.full_refine = Some(8);
    let (rc, vm) = seeded_tiny3_run(model_cfg, 7);
    let vars: std::collections::HashMap<_, _> = named_vars(&vm).into_iter().collect();
    let head = &vars["full.head.weight"];
    let zero: f32 = head
        .as_tensor()
        .abs()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar()
        .unwrap();
    assert_eq!(zero, 0.0, "the refinement head must start at zero");
    head.set(&(Tensor::randn(0f32, 1., head.shape(), &Device::Cpu).unwrap() * 0.05).unwrap())
        .unwrap();
    cbem_tests::write_run(&run, &rc, &vm).unwrap();
    cbem_train::export::export_run(&run, &out, "tiny3-full").unwrap();
    let (_, _, model) = load_run(&run).unwrap();
    let env = cbem_tests::ort_env();
    let mut engine = Engine::load_with(env, &out, 2, ONNXRUNTIME_CONV).unwrap();
    for (w, h, shift) in [(96usize, 64usize, 5.0f32), (77, 45, -6.0)] {
        let (l, r) = textured_pair(w, h, shift);
        let o = candle_forward(&model, &l, &r);
        assert_eq!(o.stages.len(), 4);
        assert_eq!(o.stages[3].scale, 1);
        let cd = tensor_plane(&o.disp).unwrap().data;
        let before = tensor_plane(&o.stages[2].disp).unwrap().data;
        let (moved, _) = abs_diff(&cd, &before);
        let (od, _) = engine.run(&l, &r).unwrap();
        let (dmax, dmean) = abs_diff(&cd, &od.data);
        eprintln!("cascade + full refinement {w}x{h}: disparity max {dmax:.2e} mean {dmean:.2e}; refinement moved it by up to {moved:.3} px");
        assert!(moved > 1e-2, "{w}x{h}: the refinement changed nothing");
        assert!(
            dmax <= CASCADE_TOL,
            "{w}x{h}: disparity max abs diff {dmax}"
        );
    }
}

/// The seeded last-stage graph (`core_last.onnx`, docs/DESIGN.md §8) against candle's
/// `forward_last_seeded` at the cascade tolerance, on an even and an odd size, with seeds that
/// are not a multiple of the stage's block; and the seed must matter (else the test is vacuous).
#[test]
fn exported_last_stage_matches_candle_and_follows_its_seed() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let out = tmp.path().join("model");
    write_untrained_run(&run, "tiny3", 12).unwrap();
    cbem_train::export::export_run(&run, &out, "tiny3").unwrap();
    let proto = std::fs::read(out.join(cbem_core::contract::files::CORE_LAST_ONNX)).unwrap();
    let (_, _, model) = load_run(&run).unwrap();
    let env = cbem_tests::ort_env();
    let dev = Device::Cpu;
    for (w, h, shift) in [(96usize, 64usize, 5.0f32), (77, 45, -6.0)] {
        let (l, r) = textured_pair(w, h, shift);
        let (lt, rt) = (
            plane_tensor(&l, &dev).unwrap(),
            plane_tensor(&r, &dev).unwrap(),
        );
        let seed_d = (Tensor::rand(-1f32, 1., (1, 1, h, w), &dev).unwrap() + shift as f64).unwrap();
        let seed_s = Tensor::rand(0.2f32, 2., (1, 1, h, w), &dev).unwrap();
        let (cd, cs) = model
            .forward_last_seeded(&lt, &rt, [None, None], &seed_d, &seed_s)
            .unwrap();
        let [sd, ss] = cbem_core::contract::SEED_INPUTS;
        let ins = [("left", &lt), ("right", &rt), (sd, &seed_d), (ss, &seed_s)];
        let got = run_onnx(env, &proto, &ins, &cbem_core::contract::CORE_OUTPUTS).unwrap();
        let (dmax, _) = abs_diff(&flat(&cd), &got[0]);
        let (smax, _) = abs_diff(&flat(&cs), &got[1]);
        eprintln!("last stage {w}x{h}: disparity max {dmax:.2e}, sigma max {smax:.2e}");
        assert!(
            dmax <= CASCADE_TOL,
            "{w}x{h}: disparity max abs diff {dmax}"
        );
        assert!(smax <= CASCADE_TOL, "{w}x{h}: sigma max abs diff {smax}");
        // a seed 3 px away moves the answer: the stage searches around its seed
        let moved = (&seed_d + 3.0).unwrap();
        let (md, _) = model
            .forward_last_seeded(&lt, &rt, [None, None], &moved, &seed_s)
            .unwrap();
        let (_, mean) = abs_diff(&flat(&md), &flat(&cd));
        assert!(mean > 0.1, "{w}x{h}: the seed barely matters ({mean})");
    }
}

/// The cascade with range pooling in both refinement stages (docs/DESIGN.md §3): the exported
/// graph matches candle to the cascade tolerance, and the pooling changes the disparity of the
/// same weights (else the test is vacuous).
#[test]
fn exported_cascade_with_range_pooling_matches_candle() {
    let tmp = tempfile::tempdir().unwrap();
    let env = cbem_tests::ort_env();
    let (l, r) = textured_pair(96, 64, 5.0);
    let mut plain = None;
    for pool in [0usize, 1] {
        let mut model_cfg = ModelConfig::preset("tiny3").unwrap();
        for st in &mut model_cfg.refine {
            st.range_pool = pool;
        }
        let (rc, vm) = seeded_tiny3_run(model_cfg, 12);
        let run = tmp.path().join(format!("run{pool}"));
        let out = tmp.path().join(format!("model{pool}"));
        cbem_tests::write_run(&run, &rc, &vm).unwrap();
        cbem_train::export::export_run(&run, &out, "tiny3-pool").unwrap();
        let (back, _, model) = load_run(&run).unwrap();
        assert_eq!(back.model.refine[1].range_pool, pool, "config round trip");
        let o = candle_forward(&model, &l, &r);
        let cd = tensor_plane(&o.disp).unwrap().data;
        let mut engine = Engine::load_with(env, &out, 2, ONNXRUNTIME_CONV).unwrap();
        let (od, _) = engine.run(&l, &r).unwrap();
        let (dmax, dmean) = abs_diff(&cd, &od.data);
        eprintln!("cascade, range pool {pool}: disparity max {dmax:.2e} mean {dmean:.2e}");
        assert!(dmax <= CASCADE_TOL, "pool {pool}: max abs diff {dmax}");
        match &plain {
            None => plain = Some(cd),
            Some(p) => {
                let (moved, _) = abs_diff(p, &cd);
                assert!(moved > 1e-2, "range pooling changed nothing ({moved})");
            }
        }
    }
}
