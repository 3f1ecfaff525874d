//! Model folders and the onnxruntime session that runs their core graph.

use crate::error::{Error, Result};
use cbem_core::data::raster::Plane;
use cbem_core::manifest::Manifest;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::{TensorElementType, TensorRef, ValueType};
use std::path::{Path, PathBuf};

/// The project root as seen at compile time, so that the default models are found from any working
/// directory when the binary runs from its build folder.
pub const PROJECT_ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/..");

/// Names of the core graph's inputs, in the order the contract defines them.
pub use cbem_core::contract::CORE_INPUTS as INPUTS;
/// Names of the core graph's outputs.
pub use cbem_core::contract::CORE_OUTPUTS as OUTPUTS;
/// Names of the core graph's optional standardisation inputs, f32 [1, 3] = (mean, std, w) for the
/// left and the right view. Graphs exported since their introduction hold them as overridable
/// initializers defaulting to (0, 1, 0) (per-image statistics); older graphs lack them.
pub use cbem_core::contract::STATS_INPUTS;

/// Whole-view intensity statistics that replace a view's own in the graph's standardisation.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ViewStats {
    /// Mean intensity.
    pub mean: f32,
    /// Standard deviation (population, like the graph's).
    pub std: f32,
}

/// The model folder used when `--model` is not given: `models/default` if present, else
/// `models/tiny`, each looked up under the project root and then next to the executable.
pub fn default_model_dir() -> Result<PathBuf> {
    let exe_dir = std::env::current_exe()
        .ok()
        .and_then(|p| p.parent().map(Path::to_path_buf));
    let mut bases = vec![crate::ortlib::normalise(Path::new(PROJECT_ROOT))];
    bases.extend(exe_dir);
    let mut tried = Vec::new();
    for name in ["models/default", "models/tiny"] {
        for base in &bases {
            let dir = base.join(name);
            if dir.join(cbem_core::manifest::MANIFEST_FILE).is_file() {
                return Ok(std::fs::canonicalize(&dir).unwrap_or(dir));
            }
            tried.push(dir.display().to_string());
        }
    }
    Err(Error::Usage(format!(
        "no --model given and no default model folder found (tried {})",
        tried.join(", ")
    )))
}

/// One loaded model: its manifest and an onnxruntime session on its core graph, built once and
/// reused for every pair because session creation (graph optimisation) dominates small runs.
pub struct Engine {
    dir: PathBuf,
    manifest: Manifest,
    session: Session,
    has_stats: bool,
    cbem: Option<Session>,
}

/// Inputs of a model's CBEM graph (`model.json`'s `cbem` entry): the two views as the core sees
/// them and the core's two outputs.
pub use cbem_core::contract::CBEM_INPUTS;
/// The CBEM graph's output: the probability that a pixel's disparity is off by more than 1 px.
pub use cbem_core::contract::CBEM_OUTPUT;

/// One onnxruntime session with the runner's settings: full graph optimisation, `threads`
/// intra-op threads, one inter-op thread.
fn build_session(
    env: &ort::environment::Environment,
    dir: &Path,
    file: &Path,
    name: &str,
    threads: usize,
) -> Result<Session> {
    let ctx = || format!("model {}: building the onnxruntime session", dir.display());
    Session::builder(env)
        .and_then(|b| {
            b.with_optimization_level(GraphOptimizationLevel::Level3)
                .map_err(ort::Error::<()>::from)
        })
        .and_then(|b| {
            b.with_intra_threads(threads)
                .map_err(ort::Error::<()>::from)
        })
        .and_then(|b| b.with_inter_threads(1).map_err(ort::Error::<()>::from))
        .map_err(|e| Error::ort(ctx(), e))?
        .commit_from_file(file)
        .map_err(|e| Error::ort(format!("model {}: loading {name}", dir.display()), e))
}

/// Checks a listed graph file's sha256 against model.json.
fn check_sha(dir: &Path, entry: &cbem_core::manifest::FileEntry) -> Result<PathBuf> {
    let path = dir.join(&entry.file);
    let got = cbem_core::manifest::sha256_file(&path)?;
    if got != entry.sha256 {
        return Err(Error::model(
            dir,
            format!(
                "{}: sha256 {got} does not match model.json ({})",
                entry.file, entry.sha256
            ),
        ));
    }
    Ok(path)
}

impl Engine {
    /// Reads `dir/model.json`, checks the listed files' sha256, builds the session with `threads`
    /// intra-op threads and full graph optimisation, and checks the graph against the contract.
    pub fn load(env: &ort::environment::Environment, dir: &Path, threads: usize) -> Result<Self> {
        if !dir.is_dir() {
            return Err(Error::model(dir, "folder does not exist"));
        }
        // The manifest's own errors already name the folder or file concerned.
        let manifest = Manifest::load(dir)?;
        // Only the graphs are hashed: they are the files the runner reads, and the candle
        // weights that `Manifest::verify` would also hash can be hundreds of MB.
        let core = check_sha(dir, &manifest.core)?;
        let session = build_session(env, dir, &core, &manifest.core.file, threads)?;
        // onnxruntime lists an initializer that is also a graph input among the overridable
        // initializers, not the inputs; both places are looked at so that either listing works.
        let stats_types: Vec<(String, ValueType)> = session
            .inputs()
            .iter()
            .map(|o| (o.name().to_string(), o.dtype().clone()))
            .chain(
                session
                    .overridable_initializers()
                    .iter()
                    .map(|o| (o.name().to_string(), o.dtype().clone())),
            )
            .filter(|(n, _)| STATS_INPUTS.contains(&n.as_str()))
            .collect();
        let has_stats = check_stats(dir, &stats_types)?;
        check_outlets(
            dir,
            "input",
            session
                .inputs()
                .iter()
                .filter(|o| !STATS_INPUTS.contains(&o.name()))
                .map(|o| (o.name(), o.dtype())),
            &INPUTS,
        )?;
        check_outlets(
            dir,
            "output",
            session.outputs().iter().map(|o| (o.name(), o.dtype())),
            &OUTPUTS,
        )?;
        let cbem = match &manifest.cbem {
            None => None,
            Some(entry) => {
                let file = check_sha(dir, entry)?;
                let cb = build_session(env, dir, &file, &entry.file, threads)?;
                check_outlets(
                    dir,
                    "CBEM input",
                    cb.inputs().iter().map(|o| (o.name(), o.dtype())),
                    &CBEM_INPUTS,
                )?;
                check_outlets(
                    dir,
                    "CBEM output",
                    cb.outputs().iter().map(|o| (o.name(), o.dtype())),
                    &[CBEM_OUTPUT],
                )?;
                Some(cb)
            }
        };
        Ok(Engine {
            dir: dir.to_path_buf(),
            manifest,
            session,
            has_stats,
            cbem,
        })
    }

    /// Whether the model has a CBEM graph, so the error score is CBEM's rather than sigma.
    pub fn has_cbem(&self) -> bool {
        self.cbem.is_some()
    }

    /// Whether the graph takes [`STATS_INPUTS`], i.e. whether [`Engine::run_with_stats`] can
    /// replace the per-image standardisation statistics.
    pub fn has_stats(&self) -> bool {
        self.has_stats
    }

    /// The model's manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The model folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The disparity range [min, max) in input pixels the core can answer on views upsampled by
    /// `scale` (its manifest range / `scale`).
    pub fn range_at(&self, scale: usize) -> (f32, f32) {
        let r = self.manifest.disparity_range;
        let s = scale.max(1) as f32;
        (r.min / s, r.max / s)
    }

    /// Runs the core graph on one pair of intensity planes and returns (disparity, error score),
    /// both the size of the input, disparity signed in pixels of the left view. The score is the
    /// CBEM graph's probability of an error > 1 px when the model has one (see
    /// [`Engine::has_cbem`]), else the core's sigma in pixels.
    pub fn run(&mut self, left: &Plane, right: &Plane) -> Result<(Plane, Plane)> {
        self.run_with_stats(left, right, None)
    }

    /// [`Engine::run`] with the graph standardising the views by the given (left, right)
    /// statistics instead of each plane's own, fed as (mean, std, 1). `None`, or a graph without
    /// [`STATS_INPUTS`] (see [`Engine::has_stats`]), leaves the inputs at their default: each
    /// plane's own statistics.
    pub fn run_with_stats(
        &mut self,
        left: &Plane,
        right: &Plane,
        stats: Option<(ViewStats, ViewStats)>,
    ) -> Result<(Plane, Plane)> {
        self.run_scaled(left, right, stats, 1)
    }

    /// [`Engine::run_with_stats`] with the core graph run on the views upsampled by the integer
    /// `scale` (bicubic, [`crate::resample`]); its disparity and sigma come back as the mean of
    /// each scale x scale block divided by `scale`, in pixels of the input. The CBEM graph then
    /// scores them at the input's size, as it was trained. The disparities the core can answer
    /// shrink to its range / `scale` (see [`Engine::range_at`]).
    pub fn run_scaled(
        &mut self,
        left: &Plane,
        right: &Plane,
        stats: Option<(ViewStats, ViewStats)>,
        scale: usize,
    ) -> Result<(Plane, Plane)> {
        let (disparity, sigma) = self.core_scaled(left, right, stats, scale)?;
        match self.cbem_score(left, right, &disparity, &sigma)? {
            Some(score) => Ok((disparity, score)),
            None => Ok((disparity, sigma)),
        }
    }

    /// The core graph's (disparity, sigma) for the pair at input `scale`, without CBEM: the
    /// first half of [`Engine::run_scaled`].
    pub fn core_scaled(
        &mut self,
        left: &Plane,
        right: &Plane,
        stats: Option<(ViewStats, ViewStats)>,
        scale: usize,
    ) -> Result<(Plane, Plane)> {
        if scale == 0 {
            return Err(Error::Usage("a scale must be a positive integer".into()));
        }
        if (left.width, left.height) != (right.width, right.height) {
            return Err(cbem_core::Error::SizeMismatch {
                what: "left and right views".into(),
                a_w: left.width,
                a_h: left.height,
                b_w: right.width,
                b_h: right.height,
            }
            .into());
        }
        let (w, h) = (left.width, left.height);
        let min = self.manifest.min_size;
        if w < min || h < min {
            return Err(Error::Usage(format!(
                "input is {w}x{h} but model {} needs at least {min}x{min}",
                self.dir.display()
            )));
        }
        if left.data.len() != w * h || right.data.len() != w * h {
            return Err(Error::Usage(format!(
                "plane data does not match its {w}x{h} size"
            )));
        }
        use std::borrow::Cow;
        let (lu, ru) = if scale > 1 {
            (
                Cow::Owned(crate::resample::upsample_cubic(left, scale)),
                Cow::Owned(crate::resample::upsample_cubic(right, scale)),
            )
        } else {
            (Cow::Borrowed(left), Cow::Borrowed(right))
        };
        let (cw, ch) = (w * scale, h * scale);
        let core_shape = [1usize, 1, ch, cw];
        let lt = TensorRef::from_array_view((core_shape, lu.data.as_slice()))
            .map_err(|e| Error::ort("preparing the left input", e))?;
        let rt = TensorRef::from_array_view((core_shape, ru.data.as_slice()))
            .map_err(|e| Error::ort("preparing the right input", e))?;
        let stats = stats
            .filter(|_| self.has_stats)
            .map(|(l, r)| [[l.mean, l.std, 1.0], [r.mean, r.std, 1.0]]);
        let mut inputs = ort::inputs!["left" => lt, "right" => rt];
        if let Some(st) = &stats {
            for (name, v) in STATS_INPUTS.iter().zip(st) {
                let t = TensorRef::from_array_view(([1usize, 3], v.as_slice()))
                    .map_err(|e| Error::ort(format!("preparing input {name:?}"), e))?;
                inputs.push(((*name).into(), t.into()));
            }
        }
        let dir = self.dir.clone();
        let outputs = self.session.run(inputs).map_err(|e| {
            Error::ort(
                format!(
                    "model {}: running the core graph on {cw}x{ch}",
                    dir.display()
                ),
                e,
            )
        })?;
        let extract = |name: &str| -> Result<Plane> {
            let value = outputs
                .get(name)
                .ok_or_else(|| Error::model(&dir, format!("graph returned no output {name:?}")))?;
            let arr = value.try_extract_array::<f32>().map_err(|e| {
                Error::ort(
                    format!("model {}: reading output {name:?}", dir.display()),
                    e,
                )
            })?;
            if arr.shape() != core_shape {
                return Err(Error::model(
                    &dir,
                    format!(
                        "output {name:?} has shape {:?}, the contract wants {core_shape:?}",
                        arr.shape()
                    ),
                ));
            }
            Ok(Plane {
                width: cw,
                height: ch,
                data: arr.iter().copied().collect(),
            })
        };
        let mut disparity = extract(OUTPUTS[0])?;
        let mut sigma = extract(OUTPUTS[1])?;
        drop(outputs);
        drop((lu, ru));
        if scale > 1 {
            let gain = 1.0 / scale as f32;
            disparity = crate::resample::downsample_mean(&disparity, scale, gain);
            sigma = crate::resample::downsample_mean(&sigma, scale, gain);
        }
        Ok((disparity, sigma))
    }

    /// CBEM's score of `disparity` (with the core's `sigma`) for the pair, all at the input's
    /// size; None for a model without a CBEM graph. Run apart from the core, it also scores a
    /// disparity the runner changed after the core, such as a fused one.
    pub fn cbem_score(
        &mut self,
        left: &Plane,
        right: &Plane,
        disparity: &Plane,
        sigma: &Plane,
    ) -> Result<Option<Plane>> {
        let (w, h) = (left.width, left.height);
        for p in [right, disparity, sigma] {
            if (p.width, p.height) != (w, h) || p.data.len() != w * h {
                return Err(Error::Usage(format!(
                    "CBEM inputs must all be {w}x{h}, got a {}x{} plane",
                    p.width, p.height
                )));
            }
        }
        let shape = [1usize, 1, h, w];
        let dir = self.dir.clone();
        let Some(cb) = self.cbem.as_mut() else {
            return Ok(None);
        };
        fn tensor<'a>(p: &'a Plane, shape: [usize; 4]) -> Result<TensorRef<'a, f32>> {
            TensorRef::from_array_view((shape, p.data.as_slice()))
                .map_err(|e| Error::ort("preparing a CBEM input", e))
        }
        let inputs = ort::inputs![
            "left" => tensor(left, shape)?,
            "right" => tensor(right, shape)?,
            "disparity" => tensor(disparity, shape)?,
            "sigma" => tensor(sigma, shape)?,
        ];
        let out = cb.run(inputs).map_err(|e| {
            Error::ort(
                format!("model {}: running the CBEM graph on {w}x{h}", dir.display()),
                e,
            )
        })?;
        let value = out
            .get(CBEM_OUTPUT)
            .ok_or_else(|| Error::model(&dir, "CBEM graph returned no output \"score\""))?;
        let arr = value.try_extract_array::<f32>().map_err(|e| {
            Error::ort(
                format!("model {}: reading the CBEM score", dir.display()),
                e,
            )
        })?;
        if arr.shape() != shape {
            return Err(Error::model(
                &dir,
                format!(
                    "CBEM score has shape {:?}, the contract wants {shape:?}",
                    arr.shape()
                ),
            ));
        }
        Ok(Some(Plane {
            width: w,
            height: h,
            data: arr.iter().copied().collect(),
        }))
    }
}

/// Checks the optional [`STATS_INPUTS`] found in a graph: both or neither, each an f32 tensor of
/// rank 2 (declared [1, 3]). Returns whether the graph has them.
fn check_stats(dir: &Path, found: &[(String, ValueType)]) -> Result<bool> {
    let mut names: Vec<&str> = found.iter().map(|(n, _)| n.as_str()).collect();
    names.sort_unstable();
    names.dedup();
    if names.is_empty() {
        return Ok(false);
    }
    if names.len() != STATS_INPUTS.len() {
        return Err(Error::model(
            dir,
            format!(
                "graph has {names:?} but optional stats inputs come as the pair {STATS_INPUTS:?}"
            ),
        ));
    }
    for (name, ty) in found {
        let ok = matches!(ty, ValueType::Tensor { ty, shape, .. }
            if *ty == TensorElementType::Float32 && shape.len() == 2);
        if !ok {
            return Err(Error::model(
                dir,
                format!("graph input {name:?} is {ty}, the contract wants f32 [1,3]"),
            ));
        }
    }
    Ok(true)
}

/// Checks that a graph's inputs or outputs are exactly `want`, all f32 tensors of rank 4.
fn check_outlets<'a>(
    dir: &Path,
    kind: &str,
    got: impl Iterator<Item = (&'a str, &'a ValueType)>,
    want: &[&str],
) -> Result<()> {
    let got: Vec<(&str, &ValueType)> = got.collect();
    let names: Vec<&str> = got.iter().map(|(n, _)| *n).collect();
    let mut sorted_got = names.clone();
    sorted_got.sort_unstable();
    let mut sorted_want = want.to_vec();
    sorted_want.sort_unstable();
    if sorted_got != sorted_want {
        return Err(Error::model(
            dir,
            format!("graph {kind}s are {names:?} but a core model must have {want:?} (not a cbem core model?)"),
        ));
    }
    for (name, ty) in got {
        let ok = match ty {
            ValueType::Tensor { ty, shape, .. } => {
                *ty == TensorElementType::Float32 && shape.len() == 4
            }
            _ => false,
        };
        if !ok {
            return Err(Error::model(
                dir,
                format!("graph {kind} {name:?} is {ty}, the contract wants f32 [1,1,H,W]"),
            ));
        }
    }
    Ok(())
}
