//! Shared helpers of the cross-crate tests: deterministic inputs and an exported tiny model.

#![warn(missing_docs)]

use cbem_core::plane::Plane;
use cbem_nn::config::ModelConfig;
use cbem_nn::init::{named_vars, seeded_init};
use cbem_train::config::TrainConfig;
use cbem_train::core_training::{build_model, RunConfig};
use cbem_train::run::{files, save_tensors};
use std::collections::HashMap;
use std::path::Path;

/// A textured, VHR-like intensity plane in [0, 1] (sum of incommensurate sinusoids plus blocks),
/// and the right view of it shifted by `shift` px (left(x) = right(x - shift)).
pub fn textured_pair(w: usize, h: usize, shift: f32) -> (Plane, Plane) {
    let f = |x: f32, y: f32| {
        let blocks = if ((x / 9.0).floor() as i64 + (y / 7.0).floor() as i64) % 2 == 0 {
            0.15
        } else {
            0.0
        };
        (0.45
            + 0.2 * (0.37 * x).sin() * (0.21 * y).cos()
            + 0.1 * (0.11 * x + 0.17 * y).sin()
            + blocks)
            .clamp(0.0, 1.0)
    };
    let mut l = Vec::with_capacity(w * h);
    let mut r = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            l.push(f(x as f32, y as f32));
            r.push(f(x as f32 + shift, y as f32));
        }
    }
    (Plane::new(w, h, l), Plane::new(w, h, r))
}

/// Writes a run folder holding a seeded, untrained model of `preset` (config + final weights), as
/// `cbem train` would, so that `cbem_train::export::export_run` can export it.
pub fn write_untrained_run(run: &Path, preset: &str, seed: u64) -> anyhow::Result<()> {
    std::fs::create_dir_all(run)?;
    let rc = RunConfig {
        model: ModelConfig::preset(preset)?,
        train: TrainConfig::preset(preset)?,
        data: "none".into(),
        format: "us3d".into(),
    };
    let (vm, _) = build_model(&rc.model)?;
    seeded_init(&vm, seed)?;
    write_run(run, &rc, &vm)
}

/// Writes `rc` and the current values of `vm` as a finished run folder (config + final weights).
pub fn write_run(run: &Path, rc: &RunConfig, vm: &candle_nn::VarMap) -> anyhow::Result<()> {
    std::fs::create_dir_all(run)?;
    std::fs::write(run.join(files::CONFIG), serde_json::to_string_pretty(rc)?)?;
    let t: HashMap<_, _> = named_vars(vm)
        .into_iter()
        .map(|(k, v)| (k, v.as_tensor().clone()))
        .collect();
    save_tensors(&run.join(files::WEIGHTS), &t)?;
    Ok(())
}

/// Max and mean absolute difference of two equally long slices.
pub fn abs_diff(a: &[f32], b: &[f32]) -> (f32, f32) {
    assert_eq!(a.len(), b.len());
    let mut max = 0f32;
    let mut sum = 0f64;
    for (x, y) in a.iter().zip(b) {
        let d = (x - y).abs();
        max = max.max(d);
        sum += d as f64;
    }
    (max, (sum / a.len().max(1) as f64) as f32)
}

/// Runs an ONNX model (protobuf bytes) in onnxruntime on named f32 tensors and returns the
/// named outputs flattened, so that single layers can be compared with their candle forward.
pub fn run_onnx(
    env: &ort::environment::Environment,
    bytes: &[u8],
    inputs: &[(&str, &candle_core::Tensor)],
    outputs: &[&str],
) -> anyhow::Result<Vec<Vec<f32>>> {
    use ort::session::Session;
    use ort::value::TensorRef;
    let mut session = Session::builder(env)
        .map_err(|e| anyhow::anyhow!("{e}"))?
        .commit_from_memory(bytes)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let data: Vec<(String, Vec<usize>, Vec<f32>)> = inputs
        .iter()
        .map(|(n, t)| {
            Ok((
                n.to_string(),
                t.dims().to_vec(),
                t.flatten_all()?.to_vec1::<f32>()?,
            ))
        })
        .collect::<anyhow::Result<_>>()?;
    let mut feed = Vec::new();
    for (n, shape, v) in &data {
        let t = TensorRef::from_array_view((shape.clone(), v.as_slice()))
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        feed.push((n.clone(), ort::session::SessionInputValue::from(t)));
    }
    let out = session.run(feed).map_err(|e| anyhow::anyhow!("{e}"))?;
    outputs
        .iter()
        .map(|name| {
            let v = out
                .get(*name)
                .ok_or_else(|| anyhow::anyhow!("no output {name}"))?;
            let arr = v
                .try_extract_array::<f32>()
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            Ok(arr.iter().copied().collect())
        })
        .collect()
}

/// The process's onnxruntime environment, created on first use: onnxruntime allows one per
/// process, and the tests of one file run in one process.
pub fn ort_env() -> &'static ort::environment::Environment {
    static ENV: std::sync::OnceLock<ort::environment::Environment> = std::sync::OnceLock::new();
    ENV.get_or_init(|| {
        let lib = cbem_runner::ort::locate(None)
            .unwrap_or_else(|e| panic!("{e} (run scripts/setup-ort.sh first)"));
        cbem_runner::ort::init(&lib).expect("onnxruntime init")
    })
}

/// The tensors of a safetensors file as (name, values), sorted by name: for comparing two runs'
/// weights exactly.
pub fn weights(path: &Path) -> Vec<(String, Vec<f32>)> {
    let t = candle_core::safetensors::load(path, &candle_core::Device::Cpu).unwrap();
    let mut v: Vec<(String, Vec<f32>)> = t
        .into_iter()
        .map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1().unwrap()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}
