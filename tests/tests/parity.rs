//! candle versus onnxruntime on the same exported weights.
//!
//! Tolerance for the whole stage-1 network: 1e-4 px max abs disparity difference. Both backends
//! compute in f32 but sum convolutions in a different order (~1e-7 relative per operation); a dozen
//! layers, a softmax over hypotheses and the x8 disparity scale amplify that to ~1e-5 px at most on
//! a +/-32 px range, so 1e-4 px leaves a 10x margin while still catching any real mismatch
//! (a wrong padding, shift sign or resize mode shows up as >= 1e-2 px).

use candle_core::Device;
use cbem::model::CoreModel;
use cbem::train::{load_run, plane_tensor, tensor_plane};
use cbem_runner::model::Engine;
use cbem_tests::{abs_diff, textured_pair, write_untrained_run};

const DISP_TOL: f32 = 1e-4;

fn candle_forward(
    model: &CoreModel,
    l: &cbem::data::raster::Plane,
    r: &cbem::data::raster::Plane,
) -> (Vec<f32>, Vec<f32>) {
    let dev = Device::Cpu;
    let out = model
        .forward(
            &plane_tensor(l, &dev).unwrap(),
            &plane_tensor(r, &dev).unwrap(),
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
    cbem::exporter::export_run(&run, &out, "tiny").unwrap();
    let (_, _, model) = load_run(&run).unwrap();
    let env = cbem_tests::ort_env();
    let mut engine = Engine::load(env, &out, 2).unwrap();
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
