//! Guards the shipped `models/tiny`: it loads in the runner, its files match the sha256 values of
//! its model.json, and on a fresh synthetic pair it stays well below a constant-zero prediction.

use cbem::data::synth::{domain, generate_pair};
use cbem::manifest::Manifest;
use cbem::metrics::DispStats;
use cbem_runner::model::Engine;
use std::path::Path;

#[test]
fn shipped_tiny_model_loads_verifies_and_beats_zero() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/tiny");
    let m = Manifest::load(&dir).unwrap();
    m.verify(&dir).unwrap();
    let lib = cbem_runner::ortlib::locate(None)
        .unwrap_or_else(|e| panic!("{e} (run scripts/setup-ort.sh first)"));
    let env = cbem_runner::ortlib::init(&lib).unwrap();
    let mut engine = Engine::load(&env, &dir, 2).unwrap();
    let mut cfg = domain("city-a").unwrap();
    cfg.size = 256;
    let (dmin, dmax) = (m.disparity_range.min, m.disparity_range.max);
    let (mut model, mut zero) = (DispStats::default(), DispStats::default());
    for i in 0..3 {
        let p = generate_pair(&cfg, 777, i);
        let l = p.left.intensity(Path::new("left")).unwrap();
        let r = p.right.intensity(Path::new("right")).unwrap();
        let (d, _) = engine.run(&l, &r).unwrap();
        model.accumulate(&d.data, &p.disp.data, dmin, dmax);
        zero.accumulate(&vec![0.0; d.data.len()], &p.disp.data, dmin, dmax);
    }
    eprintln!(
        "shipped tiny: EPE {:.3} vs zero {:.3}",
        model.epe(),
        zero.epe()
    );
    // The model card reports 0.43x of zero on its held-out set (0.31-0.43 on others); 0.6x leaves
    // room for the scene draw while failing for a broken or swapped model (about 1x or worse).
    assert!(
        model.epe() < 0.6 * zero.epe(),
        "EPE {} vs zero {}",
        model.epe(),
        zero.epe()
    );
}
