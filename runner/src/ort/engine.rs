//! One loaded model: its manifest and the onnxruntime sessions on its core and CBEM graphs.

use super::contract::{check_cbem, check_core, check_core_last};
use super::conv_op::{Conv3dOp, ConvUp3dOp, DOMAIN};
use super::folder::check_sha;
use super::rewrite::retarget_conv3d;
use super::spent::Spent;
use crate::error::{Error, Result};
use cbem_core::contract::{
    CBEM_INPUTS, CBEM_OUTPUT, CBEM_RIGHT_INPUT, CORE_INPUTS, CORE_OUTPUTS, SEED_INPUTS,
    STATS_INPUTS,
};
use cbem_core::manifest::Manifest;
use cbem_core::plane::Plane;
use ort::operator::OperatorDomain;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::TensorRef;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Whole-view intensity statistics that replace a view's own in the graph's standardisation.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ViewStats {
    /// Mean intensity.
    pub mean: f32,
    /// Standard deviation (population, like the graph's).
    pub std: f32,
}

/// One loaded model: its manifest and an onnxruntime session on its core graph, built once and
/// reused for every pair because session creation (graph optimisation) dominates small runs.
pub struct Engine {
    dir: PathBuf,
    manifest: Manifest,
    session: Session,
    has_stats: bool,
    cbem: Option<Session>,
    /// Whether the CBEM graph takes the right view's disparity (its left-right input).
    cbem_takes_right: bool,
    /// How many of the core graph's convolutions run on the project's kernel, and how many of
    /// those absorbed their activation.
    conv3d_nodes: (usize, usize),
    /// The seeded last-stage graph, when the folder has one.
    last: Option<Session>,
    /// Whether upscaled runs use [`Engine::core_last`] (docs/DESIGN.md §8).
    seeded_upscale: bool,
    /// Run options that hand a session's unused arena memory back after each run: with two
    /// large graphs in turn, each arena would otherwise keep its own peak.
    shrink: ort::session::RunOptions,
    /// Time and pixels of every graph run since loading.
    spent: Spent,
}

/// Which core graph a run uses.
#[derive(Clone, Copy)]
enum Graph<'a> {
    /// The whole cascade.
    Core,
    /// The last stage alone, with these seeds (disparity, sigma) at the views' size.
    Last(&'a Plane, &'a Plane),
}

/// Which kernel runs the graphs' 3-D convolutions (docs/DESIGN.md §8).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Conv3dKernel {
    /// [`Conv3dKernel::Cbem`] with the AVX-512 kernel (the runs that measured it 0.8-0.9x
    /// onnxruntime's time), [`Conv3dKernel::Onnxruntime`] elsewhere: the AVX2 kernel is only
    /// level with onnxruntime's Conv (docs/DESIGN.md §8).
    #[default]
    Auto,
    /// The project's own (`cbem-conv`), as an onnxruntime custom operator: eligible Conv nodes
    /// are retargeted when a graph is loaded; the model files stay standard ONNX. Without a
    /// register-blocked kernel (AVX-512, or AVX2 + FMA) it falls back to onnxruntime's Conv.
    Cbem,
    /// [`Conv3dKernel::Cbem`] with bf16 operands and f32 sums on the AVX-512 BF16 kernel
    /// (twice the multiply-adds per instruction; the disparity moves, docs/DESIGN.md §8).
    /// Without that kernel it runs as [`Conv3dKernel::Cbem`] would, and the report says so.
    #[serde(rename = "cbem-bf16")]
    CbemBf16,
    /// onnxruntime's own Conv.
    Onnxruntime,
}

impl Conv3dKernel {
    /// The kernel that actually runs on this machine: never [`Conv3dKernel::Auto`].
    pub fn resolve(self) -> Conv3dKernel {
        let own = match self {
            Conv3dKernel::Auto => cbem_conv::wide_kernel(),
            Conv3dKernel::CbemBf16 if cbem_conv::bf16_kernel() => return Conv3dKernel::CbemBf16,
            Conv3dKernel::Cbem | Conv3dKernel::CbemBf16 => cbem_conv::fast_kernel(),
            Conv3dKernel::Onnxruntime => false,
        };
        if own {
            Conv3dKernel::Cbem
        } else {
            Conv3dKernel::Onnxruntime
        }
    }
}

impl std::str::FromStr for Conv3dKernel {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        match s {
            "auto" => Ok(Conv3dKernel::Auto),
            "cbem" => Ok(Conv3dKernel::Cbem),
            "cbem-bf16" => Ok(Conv3dKernel::CbemBf16),
            "onnxruntime" => Ok(Conv3dKernel::Onnxruntime),
            _ => Err(format!(
                "expected auto, cbem, cbem-bf16 or onnxruntime, got {s:?}"
            )),
        }
    }
}

/// The custom operator domain for [`Conv3dKernel::Cbem`] (bf16 operands with `bf16`), its
/// kernels sized for `threads` (one per session, which keeps it alive).
fn conv_domain(threads: usize, bf16: bool) -> Result<OperatorDomain> {
    let ctx = || "registering the 3-D convolution operator".to_string();
    let op = Conv3dOp::new(threads, bf16);
    let domain = OperatorDomain::new(DOMAIN)
        .and_then(|d| d.add(op))
        .and_then(|d| d.add(ConvUp3dOp::new(threads)))
        .map_err(|e| Error::ort(ctx(), e))?;
    Ok(domain)
}

/// One onnxruntime session with the runner's settings: full graph optimisation, `threads`
/// intra-op threads, one inter-op thread, and no memory pattern: the pattern is planned per input
/// shape and kept, and tiles come in several shapes (border tiles, upscaled sub-windows), so it
/// only added peak memory (-22 % peak RSS without it, same speed; docs/DESIGN.md §8). With
/// [`Conv3dKernel::Cbem`] the graph's eligible 3-D convolutions run on the runner's kernel
/// ([`super::rewrite`]); the second value counts them.
fn build_session(
    env: &ort::environment::Environment,
    dir: &Path,
    file: &Path,
    name: &str,
    threads: usize,
    conv: Conv3dKernel,
    profile: Option<&Path>,
) -> Result<(Session, (usize, usize))> {
    let ctx = || format!("model {}: building the onnxruntime session", dir.display());
    let loading = || format!("model {}: loading {name}", dir.display());
    let bytes = std::fs::read(file).map_err(|source| Error::Io {
        path: file.to_path_buf(),
        source,
    })?;
    let conv = conv.resolve();
    let retargeted = match conv {
        Conv3dKernel::Cbem | Conv3dKernel::CbemBf16 => {
            let r =
                retarget_conv3d(&bytes).map_err(|e| Error::model(dir, format!("{name}: {e}")))?;
            (r.nodes + r.ups > 0).then_some((r.bytes, (r.nodes, r.fused)))
        }
        Conv3dKernel::Auto | Conv3dKernel::Onnxruntime => None,
    };
    let mut b = Session::builder(env)
        .and_then(|b| {
            b.with_optimization_level(GraphOptimizationLevel::Level3)
                .map_err(ort::Error::<()>::from)
        })
        .and_then(|b| {
            b.with_intra_threads(threads)
                .map_err(ort::Error::<()>::from)
        })
        .and_then(|b| b.with_inter_threads(1).map_err(ort::Error::<()>::from))
        .and_then(|b| b.with_memory_pattern(false).map_err(ort::Error::<()>::from))
        .and_then(|b| match profile {
            Some(prefix) => b.with_profiling(prefix).map_err(ort::Error::<()>::from),
            None => Ok(b),
        })
        .map_err(|e| Error::ort(ctx(), e))?;
    match retargeted {
        Some((bytes, nodes)) => {
            b = b
                .with_operators(conv_domain(threads, conv == Conv3dKernel::CbemBf16)?)
                .map_err(|e| Error::ort(ctx(), ort::Error::<()>::from(e)))?;
            let s = b
                .commit_from_memory(&bytes)
                .map_err(|e| Error::ort(loading(), e))?;
            Ok((s, nodes))
        }
        None => {
            let s = b
                .commit_from_memory(&bytes)
                .map_err(|e| Error::ort(loading(), e))?;
            Ok((s, (0, 0)))
        }
    }
}

/// Run options with onnxruntime's arena shrinkage on for the CPU arena.
fn shrinking_run_options() -> Result<ort::session::RunOptions> {
    let ctx = || "preparing onnxruntime run options".to_string();
    let mut o = ort::session::RunOptions::new().map_err(|e| Error::ort(ctx(), e))?;
    o.set("memory.enable_memory_arena_shrinkage", "cpu:0")
        .map_err(|e| Error::ort(ctx(), e))?;
    Ok(o)
}

/// A plane as the [1, 1, H, W] tensor the graphs take.
fn tensor<'a>(p: &'a Plane, shape: [usize; 4], what: &str) -> Result<TensorRef<'a, f32>> {
    TensorRef::from_array_view((shape, p.data.as_slice()))
        .map_err(|e| Error::ort(format!("preparing {what}"), e))
}

impl Engine {
    /// Reads `dir/model.json`, checks the listed files' sha256, builds the session with `threads`
    /// intra-op threads and full graph optimisation, and checks the graph against the contract.
    /// 3-D convolutions run on [`Conv3dKernel::default`].
    pub fn load(env: &ort::environment::Environment, dir: &Path, threads: usize) -> Result<Self> {
        Self::load_with(env, dir, threads, Conv3dKernel::default())
    }

    /// [`Engine::load`] with the 3-D convolutions on `conv`.
    pub fn load_with(
        env: &ort::environment::Environment,
        dir: &Path,
        threads: usize,
        conv: Conv3dKernel,
    ) -> Result<Self> {
        Self::load_inner(env, dir, threads, conv, None)
    }

    /// [`Engine::load_with`], with onnxruntime's profiler on for the core graph's session: it
    /// writes a Chrome-trace JSON file named from `prefix` (see [`Engine::end_profiling`]).
    pub fn load_profiled(
        env: &ort::environment::Environment,
        dir: &Path,
        threads: usize,
        conv: Conv3dKernel,
        prefix: &Path,
    ) -> Result<Self> {
        Self::load_inner(env, dir, threads, conv, Some(prefix))
    }

    fn load_inner(
        env: &ort::environment::Environment,
        dir: &Path,
        threads: usize,
        conv: Conv3dKernel,
        profile: Option<&Path>,
    ) -> Result<Self> {
        if !dir.is_dir() {
            return Err(Error::model(dir, "folder does not exist"));
        }
        // The manifest's own errors already name the folder or file concerned.
        let manifest = Manifest::load(dir)?;
        // Only the graphs are hashed: they are the files the runner reads, and the candle
        // weights that `Manifest::verify` would also hash can be hundreds of MB.
        let core = check_sha(dir, &manifest.core)?;
        let (session, conv3d_nodes) =
            build_session(env, dir, &core, &manifest.core.file, threads, conv, profile)?;
        let has_stats = check_core(dir, &session)?;
        let (cbem, cbem_takes_right) = match &manifest.cbem {
            None => (None, false),
            Some(entry) => {
                let file = check_sha(dir, entry)?;
                let (cb, _) = build_session(env, dir, &file, &entry.file, threads, conv, None)?;
                let takes_right = check_cbem(dir, &cb)?;
                (Some(cb), takes_right)
            }
        };
        let last = match &manifest.core_last {
            None => None,
            Some(entry) => {
                let file = check_sha(dir, entry)?;
                let (s, _) = build_session(env, dir, &file, &entry.file, threads, conv, None)?;
                check_core_last(dir, &s)?;
                Some(s)
            }
        };
        Ok(Engine {
            dir: dir.to_path_buf(),
            manifest,
            session,
            has_stats,
            cbem,
            cbem_takes_right,
            conv3d_nodes,
            last,
            seeded_upscale: false,
            shrink: shrinking_run_options()?,
            spent: Spent::default(),
        })
    }

    /// Ends the core session's profiling and returns the trace file onnxruntime wrote (every
    /// run since the session was built). Only meaningful after [`Engine::load_profiled`].
    pub fn end_profiling(&mut self) -> Result<PathBuf> {
        let f = self.session.end_profiling().map_err(|e| {
            Error::ort(
                format!("model {}: ending the profiler", self.dir.display()),
                e,
            )
        })?;
        Ok(PathBuf::from(f))
    }

    /// How many of the core graph's 3-D convolutions run on the project's kernel
    /// ([`Conv3dKernel::Cbem`]; 0 with onnxruntime's), and how many of those absorbed the
    /// activation that followed them.
    pub fn conv3d_nodes(&self) -> (usize, usize) {
        self.conv3d_nodes
    }

    /// Whether the model has the seeded last-stage graph.
    pub fn has_core_last(&self) -> bool {
        self.last.is_some()
    }

    /// Makes upscaled runs use the seeded last stage (on) or the whole cascade (off, the
    /// default); fails when turning it on for a model without that graph.
    pub fn set_seeded_upscale(&mut self, on: bool) -> Result<()> {
        if on && self.last.is_none() {
            return Err(Error::model(
                &self.dir,
                format!(
                    "has no {}, so its upscaled runs cannot use the seeded last stage \
                     (a single-stage model has none; re-emitting a cascade's folder adds it)",
                    cbem_core::contract::files::CORE_LAST_ONNX
                ),
            ));
        }
        self.seeded_upscale = on;
        Ok(())
    }

    /// Whether upscaled runs use the seeded last stage (see [`Engine::set_seeded_upscale`]).
    pub fn seeded_upscale(&self) -> bool {
        self.seeded_upscale && self.last.is_some()
    }

    /// Whether the model has a CBEM graph, so the error score is CBEM's rather than sigma.
    pub fn has_cbem(&self) -> bool {
        self.cbem.is_some()
    }

    /// Whether the CBEM graph takes the right view's disparity ([`CBEM_RIGHT_INPUT`]): then
    /// every score needs the core's run on the mirrored pair too (docs/DESIGN.md §5).
    pub fn cbem_takes_right(&self) -> bool {
        self.cbem_takes_right
    }

    /// The right view's disparity in the left view's sign (x_l = x_r + d) when the CBEM graph
    /// takes it, else None: the core on the mirrored, swapped pair (swapped `stats`), flipped
    /// back.
    pub fn right_disparity_for_cbem(
        &mut self,
        left: &Plane,
        right: &Plane,
        stats: Option<(ViewStats, ViewStats)>,
    ) -> Result<Option<Plane>> {
        if !self.cbem_takes_right {
            return Ok(None);
        }
        let (d, _) = self.core(&right.flip_x(), &left.flip_x(), stats.map(|(a, b)| (b, a)))?;
        Ok(Some(d.flip_x()))
    }

    /// Whether the graph takes [`STATS_INPUTS`], i.e. whether the stats of [`Engine::core`] can
    /// replace the per-image standardisation statistics.
    pub fn has_stats(&self) -> bool {
        self.has_stats
    }

    /// The model's manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Time and pixels of every graph run since the engine was loaded.
    pub fn spent(&self) -> Spent {
        self.spent
    }

    /// The model folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The disparity range [min, max) in input pixels the core can answer on views upsampled by
    /// `factor` (its manifest range / `factor`).
    pub fn range_at(&self, factor: f32) -> (f32, f32) {
        let r = self.manifest.disparity_range;
        let s = factor.max(1.0);
        (r.min / s, r.max / s)
    }

    /// Runs the core and (if present) the CBEM graph on one pair of intensity planes and returns
    /// (disparity, error score), both the size of the input, disparity signed in pixels of the
    /// left view. The score is CBEM's probability of an error > 1 px when the model has a CBEM
    /// graph (see [`Engine::has_cbem`]), else the core's sigma in pixels.
    pub fn run(&mut self, left: &Plane, right: &Plane) -> Result<(Plane, Plane)> {
        let (disparity, sigma) = self.core(left, right, None)?;
        let rd = self.right_disparity_for_cbem(left, right, None)?;
        match self.cbem_score(left, right, &disparity, &sigma, rd.as_ref())? {
            Some(score) => Ok((disparity, score)),
            None => Ok((disparity, sigma)),
        }
    }

    /// Fails unless `left` and `right` are a pair the core accepts: the same size, at least the
    /// model's minimum, data matching the size.
    pub fn check_pair(&self, left: &Plane, right: &Plane) -> Result<()> {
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
            return Err(Error::InputTooSmall {
                width: w,
                height: h,
                model: self.dir.clone(),
                min,
            });
        }
        if left.data.len() != w * h || right.data.len() != w * h {
            return Err(Error::Mismatch(format!(
                "plane data does not match its {w}x{h} size"
            )));
        }
        Ok(())
    }

    /// The core graph's (disparity, sigma) for the pair, without CBEM. `stats` replaces the
    /// views' own standardisation statistics, fed as (mean, std, 1); `None`, or a graph without
    /// [`STATS_INPUTS`] (see [`Engine::has_stats`]), leaves each plane's own.
    pub fn core(
        &mut self,
        left: &Plane,
        right: &Plane,
        stats: Option<(ViewStats, ViewStats)>,
    ) -> Result<(Plane, Plane)> {
        self.run_graph(Graph::Core, left, right, stats)
    }

    /// The seeded last-stage graph's (disparity, sigma) for the pair: the core's last
    /// refinement stage alone, fed `seed_disp` / `seed_sigma` (the views' size, their pixels)
    /// in place of the earlier stages' answer. Fails for a model without that graph.
    pub fn core_last(
        &mut self,
        left: &Plane,
        right: &Plane,
        stats: Option<(ViewStats, ViewStats)>,
        seed_disp: &Plane,
        seed_sigma: &Plane,
    ) -> Result<(Plane, Plane)> {
        for p in [seed_disp, seed_sigma] {
            if (p.width, p.height) != (left.width, left.height)
                || p.data.len() != p.width * p.height
            {
                return Err(Error::Mismatch(format!(
                    "seeds must be {}x{} like the views, got a {}x{} plane",
                    left.width, left.height, p.width, p.height
                )));
            }
        }
        self.run_graph(Graph::Last(seed_disp, seed_sigma), left, right, stats)
    }

    fn run_graph(
        &mut self,
        graph: Graph<'_>,
        left: &Plane,
        right: &Plane,
        stats: Option<(ViewStats, ViewStats)>,
    ) -> Result<(Plane, Plane)> {
        self.check_pair(left, right)?;
        let (w, h) = (left.width, left.height);
        let shape = [1usize, 1, h, w];
        let lt = tensor(left, shape, "the left input")?;
        let rt = tensor(right, shape, "the right input")?;
        let stats = stats
            .filter(|_| self.has_stats)
            .map(|(l, r)| [[l.mean, l.std, 1.0], [r.mean, r.std, 1.0]]);
        let mut inputs = ort::inputs![CORE_INPUTS[0] => lt, CORE_INPUTS[1] => rt];
        if let Graph::Last(sd, ss) = graph {
            for (name, p) in SEED_INPUTS.iter().zip([sd, ss]) {
                inputs.push(((*name).into(), tensor(p, shape, name)?.into()));
            }
        }
        if let Some(st) = &stats {
            for (name, v) in STATS_INPUTS.iter().zip(st) {
                let t = TensorRef::from_array_view(([1usize, 3], v.as_slice()))
                    .map_err(|e| Error::ort(format!("preparing input {name:?}"), e))?;
                inputs.push(((*name).into(), t.into()));
            }
        }
        let dir = self.dir.clone();
        let started = Instant::now();
        let (session, what) = match graph {
            Graph::Core => (&mut self.session, "core graph"),
            Graph::Last(..) => match self.last.as_mut() {
                Some(s) => (s, "seeded last-stage graph"),
                None => return Err(Error::model(&dir, "has no seeded last-stage graph")),
            },
        };
        let run = if self.seeded_upscale {
            session.run_with_options(inputs, &self.shrink)
        } else {
            session.run(inputs)
        };
        let outputs = run.map_err(|e| {
            Error::ort(
                format!("model {}: running the {what} on {w}x{h}", dir.display()),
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
            if arr.shape() != shape {
                return Err(Error::model(
                    &dir,
                    format!(
                        "output {name:?} has shape {:?}, the contract wants {shape:?}",
                        arr.shape()
                    ),
                ));
            }
            Ok(Plane {
                width: w,
                height: h,
                data: arr.iter().copied().collect(),
            })
        };
        let answer = (extract(CORE_OUTPUTS[0])?, extract(CORE_OUTPUTS[1])?);
        let spend = match graph {
            Graph::Core => &mut self.spent.core,
            Graph::Last(..) => &mut self.spent.core_last,
        };
        spend.add(w * h, started.elapsed());
        Ok(answer)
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
        right_disparity: Option<&Plane>,
    ) -> Result<Option<Plane>> {
        let (w, h) = (left.width, left.height);
        for p in [right, disparity, sigma].into_iter().chain(right_disparity) {
            if (p.width, p.height) != (w, h) || p.data.len() != w * h {
                return Err(Error::Mismatch(format!(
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
        let started = Instant::now();
        let what = "a CBEM input";
        let mut inputs = ort::inputs![
            CBEM_INPUTS[0] => tensor(left, shape, what)?,
            CBEM_INPUTS[1] => tensor(right, shape, what)?,
            CBEM_INPUTS[2] => tensor(disparity, shape, what)?,
            CBEM_INPUTS[3] => tensor(sigma, shape, what)?,
        ];
        match (self.cbem_takes_right, right_disparity) {
            (true, Some(rd)) => {
                inputs.push((CBEM_RIGHT_INPUT.into(), tensor(rd, shape, what)?.into()))
            }
            (false, None) => {}
            (takes, _) => {
                return Err(Error::Mismatch(format!(
                    "this CBEM graph {} the right view's disparity",
                    if takes { "needs" } else { "takes no" }
                )))
            }
        }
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
        let score = Plane {
            width: w,
            height: h,
            data: arr.iter().copied().collect(),
        };
        self.spent.cbem.add(w * h, started.elapsed());
        Ok(Some(score))
    }
}
