//! Composite blocks of the core, each on its own: the candle forward versus its ONNX emission in
//! onnxruntime (docs/DESIGN.md §9: the blocks are not generated from one description, so each
//! gets a parity test of its own; the whole cascade is `cascade_parity.rs`, CBEM `cbem_parity.rs`).
//!
//! Tolerance 1e-4 (absolute): a block is a dozen convolutions in f32 whose only difference
//! between the backends is summation order (~1e-7 relative per operation on values of order
//! 1-10, growing with depth); a wrong padding, stride, skip or weight name shows up as >= 1e-2.

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use cbem_export::{Dim, GraphBuilder};
use cbem_nn::config::ModelConfig;
use cbem_nn::init::seeded_init;
use cbem_nn::model::{Aggregation, FeatureNet, RefineStage};
use cbem_tests::{abs_diff, ort_env, run_onnx};

const BLOCK_TOL: f32 = 1e-4;

fn dims_of(t: &Tensor) -> Vec<Dim> {
    t.dims().iter().map(|&d| Dim::Fixed(d as i64)).collect()
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

/// Compares the candle outputs `want` with those of the graph `body` emits on the inputs `ins`.
fn check(
    what: &str,
    ins: &[(&str, &Tensor)],
    want: &[Tensor],
    body: impl FnOnce(&mut GraphBuilder, &[String]) -> Vec<String>,
) {
    let mut g = GraphBuilder::new(what);
    let names_in: Vec<String> = ins.iter().map(|(n, t)| g.input(n, &dims_of(t))).collect();
    let ys = body(&mut g, &names_in);
    assert_eq!(ys.len(), want.len());
    let names: Vec<String> = (0..ys.len()).map(|i| format!("y{i}")).collect();
    for ((y, n), w) in ys.iter().zip(&names).zip(want) {
        g.output(y, n, &dims_of(w));
    }
    let bytes = cbem_export::encode(&g.finish("test"));
    let outs: Vec<&str> = names.iter().map(String::as_str).collect();
    let got = run_onnx(ort_env(), &bytes, ins, &outs).unwrap();
    for ((w, o), n) in want.iter().zip(&got).zip(&names) {
        let w = flat(w);
        let (max, mean) = abs_diff(&w, o);
        let scale = w.iter().fold(0f32, |a, v| a.max(v.abs()));
        eprintln!("{what} {n}: max {max:.2e} mean {mean:.2e} (values up to {scale:.2})");
        assert!(scale > 1e-3, "{what} {n}: trivial output");
        assert!(max <= BLOCK_TOL, "{what} {n}: max abs diff {max}");
    }
}

fn varmap() -> (VarMap, VarBuilder<'static>) {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    (vm, vb)
}

#[test]
fn feature_net_matches_onnxruntime_at_every_level() {
    let cfg = ModelConfig::preset("tiny3").unwrap();
    let (vm, vb) = varmap();
    let feat = FeatureNet::new(vb.pp("feat"), &cfg).unwrap();
    seeded_init(&vm, 11).unwrap();
    let x = Tensor::randn(0f32, 1., (1, 1, 64, 96), &Device::Cpu).unwrap();
    let levels = feat.forward_levels(&x).unwrap();
    assert_eq!(levels.len(), 3, "stage 1 and the two refinement levels");
    let want: Vec<Tensor> = levels
        .iter()
        .flat_map(|(a, b)| [a.clone(), b.clone()])
        .collect();
    check("feature_net", &[("x", &x)], &want, |g, n| {
        feat.emit_levels(g, &n[0])
            .unwrap()
            .into_iter()
            .flat_map(|(a, b)| [a, b])
            .collect()
    });
}

#[test]
fn stage1_aggregation_matches_onnxruntime() {
    let cfg = ModelConfig::preset("tiny").unwrap();
    let cin = cfg.groups + 2 * cfg.concat_channels;
    let (vm, vb) = varmap();
    let agg = Aggregation::new(vb.pp("agg1"), cin, &cfg).unwrap();
    seeded_init(&vm, 12).unwrap();
    let d = cfg.stage1_hypotheses();
    let v = Tensor::randn(0f32, 1., (1, cin, d, 8, 12), &Device::Cpu).unwrap();
    let want = agg.forward(&v).unwrap();
    check("stage1_aggregation", &[("v", &v)], &[want], |g, n| {
        vec![agg.emit(g, &n[0]).unwrap()]
    });
}

#[test]
fn refinement_stage_matches_onnxruntime() {
    let cfg = ModelConfig::preset("tiny3").unwrap();
    let rc = &cfg.refine[0];
    let (vm, vb) = varmap();
    let stage = RefineStage::new(vb, 2, 4, rc, cfg.dmax).unwrap();
    seeded_init(&vm, 13).unwrap();
    let dev = Device::Cpu;
    let (h, w) = (16, 24);
    let feats = |c: usize| Tensor::randn(0f32, 1., (1, c, h, w), &dev).unwrap();
    let (gl, cl, gr, cr) = (
        feats(rc.gwc_channels),
        feats(rc.concat_channels),
        feats(rc.gwc_channels),
        feats(rc.concat_channels),
    );
    // the previous stage's estimate at half the resolution, in its pixels (|d| < dmax / 8)
    let d_prev = Tensor::rand(-3f32, 3., (1, 1, h / 2, w / 2), &dev).unwrap();
    let s_prev = Tensor::rand(0.2f32, 2., (1, 1, h / 2, w / 2), &dev).unwrap();
    let (d, s) = stage
        .forward(
            &(gl.clone(), cl.clone()),
            &(gr.clone(), cr.clone()),
            &d_prev,
            &s_prev,
        )
        .unwrap();
    let ins = [
        ("gl", &gl),
        ("cl", &cl),
        ("gr", &gr),
        ("cr", &cr),
        ("d", &d_prev),
        ("s", &s_prev),
    ];
    check("refinement_stage", &ins, &[d, s], |g, n| {
        let fl = (n[0].clone(), n[1].clone());
        let fr = (n[2].clone(), n[3].clone());
        let (d, s) = stage.emit(g, &fl, &fr, &n[4], &n[5]).unwrap();
        vec![d, s]
    });
}
