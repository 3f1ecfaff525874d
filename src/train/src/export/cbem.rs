//! Adding CBEM to an exported model folder (`cbem.onnx` + its checksum and provenance).

use crate::cbem_training::load_cbem_run;
use crate::core_training::load_core;
use crate::error::{Error, Result};
use crate::finetune::FinetuneRunConfig;
use crate::run::{files, read_json, Latest};
use candle_core::Device;
use cbem_core::contract::files::CBEM_ONNX;
use cbem_core::contract::{CBEM_INPUTS, CBEM_OUTPUT, CBEM_RIGHT_INPUT};
use cbem_core::fsutil;
use cbem_core::manifest::{sha256_file, FileEntry, Manifest};
use cbem_nn::init::named_vars;
use std::path::{Path, PathBuf};

/// The run a model folder was exported from, when it is a fine-tuning run made under the CBEM
/// run `cbem_run` (same folder after canonicalisation).
fn finetuned_core(m: &Manifest, cbem_run: &Path) -> Option<PathBuf> {
    let run = PathBuf::from(m.provenance["run"].as_str()?);
    let cfg: FinetuneRunConfig = read_json(&run.join(files::CONFIG)).ok()?;
    let same =
        std::fs::canonicalize(&cfg.cbem_run).ok()? == std::fs::canonicalize(cbem_run).ok()?;
    same.then_some(run)
}

/// Adds `cbem.onnx` (from the CBEM run `run`) and its checksum to the existing model folder
/// `model_dir`, whose `model.json` gets `cbem` set and a `provenance.cbem` entry.
///
/// This is a step of its own rather than part of `cbem export` so that a shipped or exported
/// core folder gains CBEM without being re-exported (its `core.onnx` and checksums stay byte
/// for byte). Because CBEM was trained on one core's errors, the folder's `core.safetensors`
/// must hold exactly the weights of the core run the CBEM run names; otherwise this fails.
pub fn export_cbem(run: &Path, model_dir: &Path) -> Result<Manifest> {
    let (rc, _, model) = load_cbem_run(run)?;
    let mut m = Manifest::load(model_dir)?;
    let wfile = m.weights.as_ref().ok_or_else(|| Error::NoCoreWeights {
        model_dir: model_dir.to_path_buf(),
    })?;
    let shipped = candle_core::safetensors::load(model_dir.join(&wfile.file), &Device::Cpu)?;
    // The folder's core is the one CBEM was trained on, or a fine-tuning of it under this very
    // CBEM run (step 3 of the routine), named by the export's provenance.
    let core_run = finetuned_core(&m, run).unwrap_or(rc.core.clone());
    let (_, core_vm, _) = load_core(&core_run)?;
    let core_vars = named_vars(&core_vm);
    let same = core_vars.len() == shipped.len()
        && core_vars.iter().all(|(k, v)| {
            shipped.get(k).is_some_and(|t| {
                t.dims() == v.dims()
                    && t.flatten_all().and_then(|t| t.to_vec1::<f32>()).ok()
                        == v.flatten_all().and_then(|t| t.to_vec1::<f32>()).ok()
            })
        });
    if !same {
        return Err(Error::CoreMismatch {
            model_dir: model_dir.to_path_buf(),
            core_run,
        });
    }
    let proto = model.to_onnx()?;
    let path = model_dir.join(CBEM_ONNX);
    fsutil::write_atomic(&path, &cbem_export::encode(&proto))?;
    let latest: Option<Latest> = read_json(&run.join(files::LATEST)).ok();
    m.cbem = Some(FileEntry {
        file: CBEM_ONNX.into(),
        sha256: sha256_file(&path)?,
    });
    let mut inputs = CBEM_INPUTS.to_vec();
    if rc.cbem.lr_input {
        inputs.push(CBEM_RIGHT_INPUT);
    }
    let entry = serde_json::json!({
        "run": run.display().to_string(),
        "core_run": rc.core.display().to_string(),
        "labelled": rc.labelled.display().to_string(),
        "steps": latest.map(|l| l.step),
        "config": serde_json::to_value(&rc).unwrap_or_default(),
        "inputs": inputs, "output": CBEM_OUTPUT,
    });
    if !m.provenance.is_object() {
        m.provenance = serde_json::json!({});
    }
    m.provenance["cbem"] = entry;
    m.save(model_dir)?;
    Ok(m)
}
