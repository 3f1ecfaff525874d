//! A trained core run folder -> a model folder the runner executes (`core.onnx`,
//! `core.safetensors`, `model.json` with checksums, config and provenance).

use crate::core_training::load_run;
use crate::error::{Error, Result};
use crate::run::{files, read_json, save_tensors, Latest};
use cbem_core::manifest::{sha256_file, DispRange, FileEntry, Manifest, FORMAT_VERSION};
use cbem_core::{contract, fsutil};
use cbem_nn::init::named_vars;
use std::collections::HashMap;
use std::path::Path;

pub use cbem_core::contract::INPUT_DESCRIPTION;

/// Exports the run at `run` into the model folder `out` (created if needed).
pub fn export_run(run: &Path, out: &Path, name: &str) -> Result<Manifest> {
    let (rc, vm, model) = load_run(run)?;
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let proto = model.to_onnx()?;
    let core = out.join(contract::files::CORE_ONNX);
    fsutil::write_atomic(&core, &cbem_export::encode(&proto))?;
    let core_last = write_core_last(&model, out)?;
    let weights = out.join(contract::files::CORE_WEIGHTS);
    let tensors: HashMap<_, _> = named_vars(&vm)
        .into_iter()
        .map(|(k, v)| (k, v.as_tensor().clone()))
        .collect();
    save_tensors(&weights, &tensors)?;
    let latest: Option<Latest> = std::fs::read_to_string(run.join(files::LATEST))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    let extra: serde_json::Value = std::fs::read_to_string(run.join(files::PROVENANCE))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(serde_json::Value::Null);
    let provenance = serde_json::json!({
        "run": run.display().to_string(),
        "data": rc.data.display().to_string(),
        "format": rc.format,
        "steps": latest.as_ref().map(|l| l.step),
        "train_secs": latest.as_ref().map(|l| l.train_secs),
        "trainer": extra,
        "exporter": format!("cbem {}", env!("CARGO_PKG_VERSION")),
    });
    let m = Manifest {
        format: "cbem-model".into(),
        format_version: FORMAT_VERSION,
        name: name.to_string(),
        core: FileEntry {
            file: contract::files::CORE_ONNX.into(),
            sha256: sha256_file(&core)?,
        },
        cbem: None,
        core_last,
        weights: Some(FileEntry {
            file: contract::files::CORE_WEIGHTS.into(),
            sha256: sha256_file(&weights)?,
        }),
        input: INPUT_DESCRIPTION.into(),
        disparity_range: DispRange {
            min: -rc.model.dmax,
            max: rc.model.dmax,
        },
        min_size: contract::CORE_SIZE_MULTIPLE,
        // the run's own config.json: a fine-tuning run's carries its schedule and parent runs
        config: read_json::<serde_json::Value>(&run.join(files::CONFIG))?,
        provenance,
    };
    m.save(out)?;
    Ok(m)
}

/// Writes `core_last.onnx` (the seeded last stage, docs/DESIGN.md §8) into `dir` when the model
/// has refinement stages, removing a stale one otherwise; returns its manifest entry.
fn write_core_last(model: &cbem_nn::model::CoreModel, dir: &Path) -> Result<Option<FileEntry>> {
    let path = dir.join(contract::files::CORE_LAST_ONNX);
    match model.to_onnx_last()? {
        Some(proto) => {
            fsutil::write_atomic(&path, &cbem_export::encode(&proto))?;
            Ok(Some(FileEntry {
                file: contract::files::CORE_LAST_ONNX.into(),
                sha256: sha256_file(&path)?,
            }))
        }
        None => {
            if path.exists() {
                std::fs::remove_file(&path).map_err(|e| Error::io(&path, e))?;
            }
            Ok(None)
        }
    }
}

/// Re-emits `core.onnx` (and `core_last.onnx`) of the model folder `dir` from its weights and the model config in its
/// `model.json`, with this build's graph emission, and records the new checksum. The weights,
/// `cbem.onnx` and the rest of the manifest stay as they are: a graph change that computes the
/// same function (the parity tests) reaches shipped folders without retraining
/// (docs/DESIGN.md §7).
pub fn reemit_core(dir: &Path) -> Result<Manifest> {
    let mut m = Manifest::load(dir)?;
    m.verify(dir)?;
    let (cfg, vm) = crate::core_training::load_init(dir)?;
    let vb =
        candle_nn::VarBuilder::from_varmap(&vm, candle_core::DType::F32, &candle_core::Device::Cpu);
    let model = cbem_nn::model::CoreModel::new(vb, &cfg)?;
    let core = dir.join(&m.core.file);
    fsutil::write_atomic(&core, &cbem_export::encode(&model.to_onnx()?))?;
    m.core.sha256 = sha256_file(&core)?;
    m.core_last = write_core_last(&model, dir)?;
    if m.provenance.is_object() {
        m.provenance["graph_emitter"] = format!("cbem {}", env!("CARGO_PKG_VERSION")).into();
    }
    m.save(dir)?;
    Ok(m)
}
