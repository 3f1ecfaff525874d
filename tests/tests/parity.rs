//! candle versus onnxruntime on the same exported weights.
//!
//! Tolerance for the whole stage-1 network: 1e-4 px max abs disparity difference. Both backends
//! compute in f32 but sum convolutions in a different order (~1e-7 relative per operation); a dozen
//! layers, a softmax over hypotheses and the x8 disparity scale amplify that to ~1e-5 px at most on
//! a +/-32 px range, so 1e-4 px leaves a 10x margin while still catching any real mismatch
//! (a wrong padding, shift sign or resize mode shows up as >= 1e-2 px).

use candle_core::Device;
use cbem_nn::model::CoreModel;
use cbem_runner::ort::{Conv3dKernel, Engine, ViewStats};

/// These are golden tests of the exported graphs against onnxruntime's own operators, so its
/// Conv runs the 3-D convolutions here, not the runner's kernel (which `shipped.rs` checks
/// against it).
const ONNXRUNTIME_CONV: Conv3dKernel = Conv3dKernel::Onnxruntime;
use cbem_tests::{abs_diff, textured_pair, write_untrained_run};
use cbem_train::batch::{plane_tensor, tensor_plane};
use cbem_train::core_training::load_run;

const DISP_TOL: f32 = 1e-4;

fn candle_forward(
    model: &CoreModel,
    l: &cbem_core::plane::Plane,
    r: &cbem_core::plane::Plane,
) -> (Vec<f32>, Vec<f32>) {
    candle_forward_with(model, l, r, None)
}

fn candle_forward_with(
    model: &CoreModel,
    l: &cbem_core::plane::Plane,
    r: &cbem_core::plane::Plane,
    stats: Option<(ViewStats, ViewStats)>,
) -> (Vec<f32>, Vec<f32>) {
    let dev = Device::Cpu;
    let pick = |f: fn(&(ViewStats, ViewStats)) -> ViewStats| {
        stats.as_ref().map(f).map(|v| (v.mean, v.std))
    };
    let out = model
        .forward_with_stats(
            &plane_tensor(l, &dev).unwrap(),
            &plane_tensor(r, &dev).unwrap(),
            pick(|s| s.0),
            pick(|s| s.1),
        )
        .unwrap();
    (
        tensor_plane(&out.disp).unwrap().data,
        tensor_plane(&out.sigma).unwrap().data,
    )
}

#[test]
fn exported_core_matches_candle_on_two_sizes() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let out = tmp.path().join("model");
    write_untrained_run(&run, "tiny", 11).unwrap();
    cbem_train::export::export_run(&run, &out, "tiny").unwrap();
    let (_, _, model) = load_run(&run).unwrap();
    let env = cbem_tests::ort_env();
    let mut engine = Engine::load_with(env, &out, 2, ONNXRUNTIME_CONV).unwrap();
    // one size a multiple of 32, one that needs internal padding (dynamic H and W)
    for (w, h, shift) in [(96usize, 64usize, 5.0f32), (77, 45, -6.0)] {
        let (l, r) = textured_pair(w, h, shift);
        let (cd, cs) = candle_forward(&model, &l, &r);
        let (od, os) = engine.run(&l, &r).unwrap();
        assert_eq!((od.width, od.height), (w, h));
        let (dmax, dmean) = abs_diff(&cd, &od.data);
        let (smax, smean) = abs_diff(&cs, &os.data);
        eprintln!("{w}x{h}: disparity max {dmax:.2e} mean {dmean:.2e}; sigma max {smax:.2e} mean {smean:.2e}");
        assert!(dmax <= DISP_TOL, "{w}x{h}: disparity max abs diff {dmax}");
        assert!(smax <= DISP_TOL, "{w}x{h}: sigma max abs diff {smax}");
    }
}

#[test]
fn exported_core_matches_candle_with_given_stats_and_defaults_to_per_image() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let out = tmp.path().join("model");
    write_untrained_run(&run, "tiny", 12).unwrap();
    cbem_train::export::export_run(&run, &out, "tiny").unwrap();
    let (_, _, model) = load_run(&run).unwrap();
    let mut engine = Engine::load_with(cbem_tests::ort_env(), &out, 2, ONNXRUNTIME_CONV).unwrap();
    assert!(engine.has_stats(), "an exported graph has the stats inputs");
    let (l, r) = textured_pair(77, 45, 4.0);
    // Statistics far from the planes' own, so that an override that does not reach the graph
    // (onnxruntime folding the default) shows as a large difference.
    let stats = (
        ViewStats {
            mean: 0.2,
            std: 0.05,
        },
        ViewStats {
            mean: 0.7,
            std: 0.3,
        },
    );
    let (cd, cs) = candle_forward_with(&model, &l, &r, Some(stats));
    let (od, os) = engine.core(&l, &r, Some(stats)).unwrap();
    let (dmax, _) = abs_diff(&cd, &od.data);
    let (smax, _) = abs_diff(&cs, &os.data);
    eprintln!("with stats: disparity max {dmax:.2e}, sigma max {smax:.2e}");
    assert!(dmax <= DISP_TOL && smax <= DISP_TOL, "{dmax} {smax}");
    // w = 0 (the default, nothing fed) is the per-image standardisation: equal to candle's
    // stats-free forward within the parity tolerance, and clearly unlike the override.
    let (pd, _) = candle_forward(&model, &l, &r);
    let (dd, _) = engine.run(&l, &r).unwrap();
    let (dmax0, _) = abs_diff(&pd, &dd.data);
    assert!(dmax0 <= DISP_TOL, "default vs candle per-image: {dmax0}");
    let (moved, _) = abs_diff(&dd.data, &od.data);
    assert!(
        moved > 100.0 * DISP_TOL,
        "the override changed nothing ({moved})"
    );
    // Feeding each plane's own statistics reproduces the default up to f32 rounding of the
    // statistics (the graph's own are f32 reductions, these are f64 sums rounded once).
    let own = |p: &cbem_core::plane::Plane| {
        let n = p.data.len() as f64;
        let m = p.data.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
        let v = p
            .data
            .iter()
            .map(|&v| (f64::from(v) - m).powi(2))
            .sum::<f64>()
            / n;
        ViewStats {
            mean: m as f32,
            std: v.sqrt() as f32,
        }
    };
    let (ed, _) = engine.core(&l, &r, Some((own(&l), own(&r)))).unwrap();
    let (dmax1, _) = abs_diff(&dd.data, &ed.data);
    assert!(dmax1 <= DISP_TOL, "own stats fed vs default: {dmax1}");
}
