//! onnxruntime (the runner's `Engine`) against candle's own forward on the same weights and the
//! same input, in one process: `cargo bench -p cbem-tests --bench infer [-- MODEL_DIR]`.
//! Medians of 5 runs after one warm-up, 2 threads for both.

use candle_core::Device;
use cbem_core::metrics::median;
use cbem_nn::config::ModelConfig;
use cbem_runner::ort::Engine;
use cbem_tests::textured_pair;
use cbem_train::batch::plane_tensor;
use cbem_train::core_training::build_model;
use std::path::PathBuf;
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let dir = std::env::args()
        .skip(1)
        .find(|a| !a.starts_with('-'))
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/tiny"));
    let manifest = cbem_core::manifest::Manifest::load(&dir)?;
    let rc: cbem_train::core_training::RunConfig = serde_json::from_value(manifest.config.clone())?;
    let mc: ModelConfig = rc.model;
    let (mut vm, model) = build_model(&mc)?;
    let weights = manifest
        .weights
        .as_ref()
        .map(|w| dir.join(&w.file))
        .expect("model.json lists weights");
    vm.load(&weights)?;
    let mut engine = Engine::load(cbem_tests::ort_env(), &dir, 2)?;
    println!(
        "model {} ({}), threads 2 for both, medians of 5",
        dir.display(),
        mc.preset
    );
    println!("| size | candle forward | onnxruntime | candle / onnxruntime |");
    println!("|---|---|---|---|");
    for side in [512usize, 1024] {
        let (l, r) = textured_pair(side, side, 7.0);
        let dev = Device::Cpu;
        let (lt, rt) = (plane_tensor(&l, &dev)?, plane_tensor(&r, &dev)?);
        let mut c = Vec::new();
        let mut o = Vec::new();
        for i in 0..6 {
            let a = Instant::now();
            let out = model.forward(&lt, &rt)?;
            let _ = out.disp.flatten_all()?.to_vec1::<f32>()?;
            let tc = a.elapsed().as_secs_f64();
            let a = Instant::now();
            let _ = engine.run(&l, &r)?;
            let to = a.elapsed().as_secs_f64();
            if i > 0 {
                c.push(tc);
                o.push(to);
            }
        }
        let (mc_, mo) = (median(c), median(o));
        println!(
            "| {side}x{side} | {:.3} s | {:.3} s | {:.2} |",
            mc_,
            mo,
            mc_ / mo
        );
    }
    Ok(())
}
