//! Unsupervised training of the core model: Adam, random crops with per-view photometric
//! augmentation, a warm-up + cosine schedule, validation and an atomic checkpoint every epoch, a
//! JSONL log and a PNG plot of the curves. `resume` continues exactly where a run stopped: the
//! per-step random streams are derived from (seed, step), so no RNG state needs saving.

use crate::error::{Error, Result};
use crate::plot;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use cbem_core::data::augment::{center_crop, random_crop, PhotometricAug};
use cbem_core::data::dataset::{list_pairs, load_sample, Format, StereoSample};
use cbem_core::data::raster::Plane;
use cbem_core::fsutil;
use cbem_core::metrics::DispStats;
use cbem_nn::config::{ModelConfig, TrainConfig};
pub use cbem_nn::init::{named_vars, seeded_init};
use cbem_nn::loss;
use cbem_nn::model::CoreModel;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// File names inside a run folder.
pub mod files {
    /// The resolved configuration of the run.
    pub const CONFIG: &str = "config.json";
    /// Pointer to the newest complete checkpoint, written last.
    pub const LATEST: &str = "latest.json";
    /// Final weights.
    pub const WEIGHTS: &str = "model.safetensors";
    /// Training log, one JSON object per line.
    pub const LOG: &str = "log.jsonl";
    /// Plot of the curves.
    pub const CURVES: &str = "curves.png";
}

/// Everything a run needs to be reproduced; saved as `config.json` in the run folder.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunConfig {
    /// Model architecture.
    pub model: ModelConfig,
    /// Training schedule.
    pub train: TrainConfig,
    /// Training data folder.
    pub data: PathBuf,
    /// Its layout.
    pub format: String,
}

impl RunConfig {
    /// Reads `config.json` of a run folder.
    pub fn load(run: &Path) -> Result<Self> {
        read_json(&run.join(files::CONFIG))
    }
}

/// The checkpoint pointer: which files hold the newest complete state.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Latest {
    /// Steps completed.
    pub step: usize,
    /// Weights file (relative to the run folder).
    pub weights: String,
    /// Optimizer state file.
    pub optim: String,
    /// Seconds of training so far (over all resumes).
    pub train_secs: f64,
}

pub(crate) fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|source| Error::Json {
        path: path.to_path_buf(),
        source,
    })
}

pub(crate) fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(v).map_err(|source| Error::Json {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(fsutil::write_atomic(path, text.as_bytes())?)
}

/// Saves named tensors as safetensors atomically.
pub fn save_tensors(path: &Path, tensors: &HashMap<String, Tensor>) -> Result<()> {
    let tmp = fsutil::temp_path(path);
    if let Err(e) = candle_core::safetensors::save(tensors, &tmp) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e.into());
    }
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// Adam (Kingma & Ba) with bias correction; its moments are saved with every checkpoint.
pub struct Adam {
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    t: usize,
    beta1: f64,
    beta2: f64,
    eps: f64,
}

impl Adam {
    /// Adam(0.9, 0.999) over the given variables.
    pub fn new(vars: Vec<(String, Var)>) -> Result<Self> {
        let m = vars
            .iter()
            .map(|(_, v)| v.zeros_like())
            .collect::<candle_core::Result<Vec<_>>>()?;
        let v = m.clone();
        Ok(Adam {
            vars,
            m,
            v,
            t: 0,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        })
    }

    /// One update with learning rate `lr`; variables without a gradient are left alone.
    pub fn step(&mut self, grads: &candle_core::backprop::GradStore, lr: f64) -> Result<()> {
        self.t += 1;
        let bc1 = 1.0 - self.beta1.powi(self.t as i32);
        let bc2 = 1.0 - self.beta2.powi(self.t as i32);
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var) else { continue };
            let m = ((&self.m[i] * self.beta1)? + (g * (1.0 - self.beta1))?)?;
            let v = ((&self.v[i] * self.beta2)? + (g.sqr()? * (1.0 - self.beta2))?)?;
            let upd = ((&m / bc1)? / ((&v / bc2)?.sqrt()? + self.eps)?)?;
            var.set(&(var.as_tensor() - (upd * lr)?)?)?;
            // Detached: the moments would otherwise keep a chain back to every earlier step's
            // gradients alive (a leak of the whole optimizer history).
            self.m[i] = m.detach();
            self.v[i] = v.detach();
        }
        Ok(())
    }

    /// The optimizer state as named tensors (moments and the step count).
    pub fn state(&self) -> Result<HashMap<String, Tensor>> {
        let mut s = HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            s.insert(format!("m.{name}"), self.m[i].clone());
            s.insert(format!("v.{name}"), self.v[i].clone());
        }
        s.insert("t".into(), Tensor::new(&[self.t as f32], &Device::Cpu)?);
        Ok(s)
    }

    /// Restores the state saved by [`Adam::state`].
    pub fn load_state(&mut self, path: &Path) -> Result<()> {
        let s = candle_core::safetensors::load(path, &Device::Cpu)?;
        for (i, (name, _)) in self.vars.iter().enumerate() {
            let get = |k: String| {
                s.get(&k).cloned().ok_or_else(|| {
                    Error::Invalid(format!("{}: optimizer state lacks {k}", path.display()))
                })
            };
            self.m[i] = get(format!("m.{name}"))?;
            self.v[i] = get(format!("v.{name}"))?;
        }
        let t = s
            .get("t")
            .ok_or_else(|| Error::Invalid(format!("{}: no step count", path.display())))?;
        self.t = t.to_vec1::<f32>()?[0] as usize;
        Ok(())
    }
}

/// Loaded training data: samples split into training and validation.
pub struct TrainData {
    /// Training samples.
    pub train: Vec<StereoSample>,
    /// Validation samples.
    pub val: Vec<StereoSample>,
}

impl TrainData {
    /// Loads every pair of a folder; the last `val_fraction` of the sorted pairs are held out.
    pub fn load(dir: &Path, format: Format, val_fraction: f32) -> Result<Self> {
        let pairs = list_pairs(dir, format)?;
        let mut samples = pairs
            .iter()
            .map(load_sample)
            .collect::<cbem_core::Result<Vec<_>>>()?;
        let n_val = if samples.len() >= 2 {
            ((samples.len() as f32 * val_fraction).ceil() as usize).clamp(1, samples.len() - 1)
        } else {
            0
        };
        let val = samples.split_off(samples.len() - n_val);
        Ok(TrainData {
            train: samples,
            val,
        })
    }
}

pub(crate) fn planes_to_tensor(planes: &[&Plane], dev: &Device) -> Result<Tensor> {
    let (w, h) = (planes[0].width, planes[0].height);
    let mut data = Vec::with_capacity(planes.len() * w * h);
    for p in planes {
        data.extend_from_slice(&p.data);
    }
    Ok(Tensor::from_vec(data, (planes.len(), 1, h, w), dev)?)
}

/// Converts one plane to a [1, 1, H, W] tensor.
pub fn plane_tensor(p: &Plane, dev: &Device) -> Result<Tensor> {
    planes_to_tensor(&[p], dev)
}

/// Converts a [1, 1, H, W] (or [H, W]) tensor back to a plane.
pub fn tensor_plane(t: &Tensor) -> Result<Plane> {
    let dims = t.dims();
    let (h, w) = (dims[dims.len() - 2], dims[dims.len() - 1]);
    Ok(Plane::new(w, h, t.flatten_all()?.to_vec1::<f32>()?))
}

pub(crate) fn step_rng(seed: u64, step: usize) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ step as u64)
}

/// A batch of augmented random crops for one step.
pub(crate) fn make_batch(
    data: &TrainData,
    cfg: &TrainConfig,
    step: usize,
    dev: &Device,
) -> Result<(Tensor, Tensor)> {
    let (l, r, _) = make_batch_gt(data, cfg, step, dev, None)?;
    Ok((l, r))
}

/// [`make_batch`] plus, with `dmax`, the crops' ground truth and its validity mask (finite, not
/// -999, inside [-dmax, dmax)) as [B, 1, H, W] tensors; a pair without ground truth is an error
/// then. The crops and augmentation are the same either way.
#[allow(clippy::type_complexity)]
pub(crate) fn make_batch_gt(
    data: &TrainData,
    cfg: &TrainConfig,
    step: usize,
    dev: &Device,
    dmax: Option<f32>,
) -> Result<(Tensor, Tensor, Option<(Tensor, Tensor)>)> {
    let mut rng = step_rng(cfg.seed, step);
    let aug = PhotometricAug::default();
    let mut lefts = Vec::new();
    let mut rights = Vec::new();
    let (mut gts, mut valid) = (Vec::new(), Vec::new());
    for _ in 0..cfg.batch {
        let i = rng.random_range(0..data.train.len());
        let mut s = random_crop(&data.train[i], cfg.crop, cfg.crop, &mut rng);
        aug.apply(&mut s.left, &mut rng);
        aug.apply(&mut s.right, &mut rng);
        if let Some(dmax) = dmax {
            let gt = s.disp.as_ref().ok_or_else(|| {
                Error::Invalid(format!(
                    "{}: supervised training needs ground truth for every pair",
                    s.name
                ))
            })?;
            for &g in &gt.data {
                let ok = cbem_core::metrics::gt_valid(g, -dmax, dmax);
                gts.push(if ok { g } else { 0.0 });
                valid.push(if ok { 1f32 } else { 0.0 });
            }
        }
        lefts.push(s.left);
        rights.push(s.right);
    }
    let l = planes_to_tensor(&lefts.iter().collect::<Vec<_>>(), dev)?;
    let r = planes_to_tensor(&rights.iter().collect::<Vec<_>>(), dev)?;
    let gt = if dmax.is_some() {
        let shape = l.shape().clone();
        Some((
            Tensor::from_vec(gts, &shape, dev)?,
            Tensor::from_vec(valid, &shape, dev)?,
        ))
    } else {
        None
    };
    Ok((l, r, gt))
}

/// Validation figures of one epoch.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ValReport {
    /// Mean unsupervised loss over the validation pairs.
    pub loss: f32,
    /// Disparity metrics where ground truth exists.
    pub stats: Option<DispStats>,
}

/// Runs the model on whole validation pairs (centre-cropped to at most `max_side`).
pub fn validate(
    model: &CoreModel,
    val: &[StereoSample],
    tc: &TrainConfig,
    max_side: usize,
) -> Result<ValReport> {
    let dev = Device::Cpu;
    let mut loss_sum = 0f32;
    let mut stats: Option<DispStats> = None;
    let dmax = model.config().dmax;
    for s in val {
        let s = center_crop(s, max_side);
        let l = plane_tensor(&s.left, &dev)?;
        let r = plane_tensor(&s.right, &dev)?;
        let (out, parts) = forward_loss(model, &l, &r, &tc.loss)?;
        loss_sum += parts.total.to_scalar::<f32>()?;
        if let Some(gt) = &s.disp {
            let pred = tensor_plane(&out.disp)?;
            stats
                .get_or_insert_with(DispStats::default)
                .accumulate(&pred.data, &gt.data, -dmax, dmax);
        }
    }
    Ok(ValReport {
        loss: loss_sum / val.len().max(1) as f32,
        stats,
    })
}

/// The model's output on a batch and its unsupervised loss (all stages, SPEC §4). With
/// `lc.occlusion` the network also runs on (flip(right), flip(left)) in the same batch, and the
/// flipped-back right disparities mask each stage's photometric terms; that half of the batch
/// gets no loss of its own. Without occlusion and with one stage this is exactly the original
/// single-output loss.
pub fn forward_loss(
    model: &CoreModel,
    l: &Tensor,
    r: &Tensor,
    lc: &cbem_nn::config::LossConfig,
) -> Result<(cbem_nn::model::CoreOutput, loss::LossParts)> {
    let dmax = model.config().dmax;
    if !lc.occlusion {
        let out = model.forward(l, r)?;
        let parts = if out.stages.len() == 1 {
            loss::unsupervised(l, r, &out.disp, lc, dmax)?
        } else {
            loss::cascade(l, r, &out.stages, None, lc, dmax)?
        };
        return Ok((out, parts));
    }
    // The right view's pass only feeds the (gradient-free) mask: a separate forward keeps the
    // backward pass at the cost of the left view alone.
    let back = model.forward(&cbem_nn::ops::flip_x(r)?, &cbem_nn::ops::flip_x(l)?)?;
    let right: Vec<Tensor> = back
        .stages
        .iter()
        .map(|st| cbem_nn::ops::flip_x(&st.disp.detach()))
        .collect::<candle_core::Result<_>>()?;
    let out = model.forward(l, r)?;
    let parts = loss::cascade(l, r, &out.stages, Some(&right), lc, dmax)?;
    Ok((out, parts))
}

/// Options of [`train`] that are not part of the reproducible configuration.
pub struct TrainOptions {
    /// Run folder.
    pub out: PathBuf,
    /// Continue from the newest checkpoint in `out`.
    pub resume: bool,
    /// Show a progress bar.
    pub progress: bool,
    /// Stop at the first checkpoint at or after this many steps (train in sessions; continue with
    /// `resume`). `None` trains to the end.
    pub stop_at: Option<usize>,
}

/// What a call of [`train`] achieved.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    /// Steps completed in the run so far.
    pub steps_done: usize,
    /// Whether the schedule is complete (final weights written).
    pub finished: bool,
    /// The final weights, or the newest checkpoint's when stopped early.
    pub weights: PathBuf,
    /// Training seconds over all sessions of the run.
    pub train_secs: f64,
}

/// Builds the model and its variables from a configuration.
pub fn build_model(cfg: &ModelConfig) -> Result<(VarMap, CoreModel)> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let model = CoreModel::new(vb, cfg)?;
    Ok((vm, model))
}

/// Loads a trained model from a run folder (final weights, else the newest checkpoint).
pub fn load_run(run: &Path) -> Result<(RunConfig, VarMap, CoreModel)> {
    let rc = RunConfig::load(run)?;
    let (mut vm, model) = build_model(&rc.model)?;
    let final_w = run.join(files::WEIGHTS);
    let weights = if final_w.is_file() {
        final_w
    } else {
        let latest: Latest = read_json(&run.join(files::LATEST))?;
        run.join(latest.weights)
    };
    vm.load(&weights)
        .map_err(|e| Error::Invalid(format!("{}: {e}", weights.display())))?;
    Ok((rc, vm, model))
}

/// Keeps the log lines of steps up to `step`: a run killed after its last checkpoint logged steps
/// that the resumed run repeats.
pub(crate) fn truncate_log(path: &Path, step: usize) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v["step"].as_u64())
                .is_some_and(|s| s as usize <= step)
        })
        .collect();
    let mut out = kept.join("\n");
    if !out.is_empty() {
        out.push('\n');
    }
    Ok(fsutil::write_atomic(path, out.as_bytes())?)
}

/// The progress bar of a training loop (rate and ETA), at `done` of `total` steps; hidden when
/// `show` is false.
pub(crate) fn step_bar(
    label: &str,
    total: usize,
    done: usize,
    show: bool,
) -> indicatif::ProgressBar {
    if !show {
        return indicatif::ProgressBar::hidden();
    }
    let b = indicatif::ProgressBar::new(total as u64);
    b.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{{spinner}} {label} [{{bar:30}}] {{pos}}/{{len}} steps {{per_sec}} ETA {{eta}} {{msg}}"
        ))
        .expect("static template")
        .progress_chars("=> "),
    );
    b.set_position(done as u64);
    b
}

/// Steps recorded by the newest complete checkpoint of a run folder (None without one).
pub fn steps_done(run: &Path) -> Option<usize> {
    let latest: Latest = read_json(&run.join(files::LATEST)).ok()?;
    Some(latest.step)
}

/// Trains the core model (or continues it with `opts.resume`).
pub fn train(rc: &RunConfig, opts: &TrainOptions) -> Result<TrainSummary> {
    let tc = &rc.train;
    if !tc.crop.is_multiple_of(ModelConfig::SIZE_MULTIPLE) {
        return Err(Error::Invalid(format!(
            "crop {} must be a multiple of {}",
            tc.crop,
            ModelConfig::SIZE_MULTIPLE
        )));
    }
    let format: Format = rc.format.parse()?;
    let data = TrainData::load(&rc.data, format, tc.val_fraction)?;
    std::fs::create_dir_all(opts.out.join("checkpoints")).map_err(|e| Error::io(&opts.out, e))?;
    if data.train.is_empty() {
        return Err(Error::Invalid(format!(
            "{}: no training pairs",
            rc.data.display()
        )));
    }
    if let Some(small) = data
        .train
        .iter()
        .find(|s| s.left.width < tc.crop || s.left.height < tc.crop)
    {
        return Err(Error::Invalid(format!(
            "pair {} is {}x{}, smaller than the crop {}",
            small.name, small.left.width, small.left.height, tc.crop
        )));
    }
    let dev = Device::Cpu;
    let (mut vm, model) = build_model(&rc.model)?;
    let latest_path = opts.out.join(files::LATEST);
    let mut start = 0usize;
    let mut train_secs = 0f64;
    let mut adam;
    if opts.resume && latest_path.is_file() {
        let latest: Latest = read_json(&latest_path)?;
        let saved = RunConfig::load(&opts.out)?;
        if saved.model != rc.model {
            return Err(Error::Invalid(
                "--resume: the model configuration differs from the run's".into(),
            ));
        }
        vm.load(opts.out.join(&latest.weights))?;
        adam = Adam::new(named_vars(&vm))?;
        adam.load_state(&opts.out.join(&latest.optim))?;
        start = latest.step;
        train_secs = latest.train_secs;
        truncate_log(&opts.out.join(files::LOG), start)?;
    } else {
        if latest_path.is_file() {
            return Err(Error::Invalid(format!(
                "{} already holds a run; pass --resume to continue it or choose another --out",
                opts.out.display()
            )));
        }
        match &tc.init_from {
            Some(init) => {
                let (irc, ivm, _) = load_run(init)?;
                // A core trained without the full-resolution refinement may seed one with it:
                // the shared weights are copied and the refinement starts as the identity.
                let mut base = rc.model.clone();
                if irc.model.full_refine.is_none() {
                    base.full_refine = None;
                }
                if irc.model != base {
                    return Err(Error::Invalid(format!(
                        "{}: its model configuration differs from this run's",
                        init.display()
                    )));
                }
                seeded_init(&vm, tc.seed)?;
                let src: std::collections::HashMap<String, Var> =
                    named_vars(&ivm).into_iter().collect();
                for (name, dst) in named_vars(&vm) {
                    if let Some(s) = src.get(&name) {
                        dst.set(s.as_tensor())?;
                    }
                }
            }
            None => seeded_init(&vm, tc.seed)?,
        }
        adam = Adam::new(named_vars(&vm))?;
        let _ = std::fs::remove_file(opts.out.join(files::LOG));
    }
    write_json(&opts.out.join(files::CONFIG), rc)?;
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(opts.out.join(files::LOG))
        .map_err(|e| Error::io(opts.out.join(files::LOG), e))?;
    let bar = step_bar("train", tc.steps, start, opts.progress);
    let t0 = Instant::now();
    let secs_before = train_secs;
    for step in start..tc.steps {
        let ts = Instant::now();
        let mut supervised_v = None;
        let (_, parts) = if tc.supervised {
            let (l, r, gt) = make_batch_gt(&data, tc, step, &dev, Some(rc.model.dmax))?;
            let (gt, valid) = gt.expect("requested");
            let out = model.forward(&l, &r)?;
            let total = loss::supervised(&out.stages, &gt, &valid, &tc.loss)?;
            let v = total.to_scalar::<f32>()?;
            let parts = loss::LossParts {
                total,
                appearance: 0.0,
                smoothness: 0.0,
                census: 0.0,
                kept: loss::mask_fraction(&valid)?,
            };
            supervised_v = Some(v);
            (out, parts)
        } else {
            let (l, r) = make_batch(&data, tc, step, &dev)?;
            forward_loss(&model, &l, &r, &tc.loss.at_step(step))?
        };
        let grads = parts.total.backward()?;
        let lr = tc.lr_at(step);
        adam.step(&grads, lr)?;
        let loss_v = parts.total.to_scalar::<f32>()?;
        if !loss_v.is_finite() {
            return Err(Error::Invalid(format!(
                "loss became {loss_v} at step {step}; lower the learning rate"
            )));
        }
        let mut line = serde_json::json!({
            "kind": "train", "step": step + 1, "loss": loss_v, "appearance": parts.appearance,
            "smoothness": parts.smoothness, "census": parts.census, "kept": parts.kept, "lr": lr, "step_secs": ts.elapsed().as_secs_f64(),
        });
        if let Some(v) = supervised_v {
            line["supervised"] = v.into();
        }
        writeln!(log, "{line}").map_err(|e| Error::io(opts.out.join(files::LOG), e))?;
        bar.set_message(format!("loss {loss_v:.4}"));
        bar.inc(1);
        let done = step + 1;
        if done % tc.steps_per_epoch == 0 || done == tc.steps {
            let val = validate(&model, &data.val, tc, 256)?;
            let mut line = serde_json::json!({"kind": "val", "step": done, "epoch": done / tc.steps_per_epoch, "loss": val.loss});
            if let Some(s) = &val.stats {
                line["epe"] = s.epe().into();
                line["d1"] = s.d1().into();
                line["bad1"] = s.bad1().into();
            }
            writeln!(log, "{line}").map_err(|e| Error::io(opts.out.join(files::LOG), e))?;
            log.flush()
                .map_err(|e| Error::io(opts.out.join(files::LOG), e))?;
            train_secs = secs_before + t0.elapsed().as_secs_f64();
            checkpoint(&opts.out, &vm, &adam, done, train_secs)?;
            if let Some(s) = &val.stats {
                bar.println(format!(
                    "step {done}: val loss {:.4}  EPE {:.3}  D1 {:.2}%  bad1 {:.2}%",
                    val.loss,
                    s.epe(),
                    100.0 * s.d1(),
                    100.0 * s.bad1()
                ));
            }
            let _ = plot::plot_log(&opts.out.join(files::LOG), &opts.out.join(files::CURVES));
            if done < tc.steps && opts.stop_at.is_some_and(|s| done >= s) {
                bar.finish_and_clear();
                let latest: Latest = read_json(&latest_path)?;
                return Ok(TrainSummary {
                    steps_done: done,
                    finished: false,
                    weights: opts.out.join(latest.weights),
                    train_secs,
                });
            }
        }
    }
    bar.finish_and_clear();
    let final_w = opts.out.join(files::WEIGHTS);
    save_tensors(&final_w, &var_tensors(&vm))?;
    Ok(TrainSummary {
        steps_done: tc.steps,
        finished: true,
        weights: final_w,
        train_secs,
    })
}

pub(crate) fn var_tensors(vm: &VarMap) -> HashMap<String, Tensor> {
    named_vars(vm)
        .into_iter()
        .map(|(k, v)| (k, v.as_tensor().clone()))
        .collect()
}

/// Writes weights and optimizer state for `step`, then the `latest.json` pointer, then removes
/// older checkpoints. A kill at any point leaves the previous pointer and its files intact.
pub(crate) fn checkpoint(
    out: &Path,
    vm: &VarMap,
    adam: &Adam,
    step: usize,
    train_secs: f64,
) -> Result<()> {
    let w = format!("checkpoints/weights-{step:07}.safetensors");
    let o = format!("checkpoints/optim-{step:07}.safetensors");
    save_tensors(&out.join(&w), &var_tensors(vm))?;
    save_tensors(&out.join(&o), &adam.state()?)?;
    write_json(
        &out.join(files::LATEST),
        &Latest {
            step,
            weights: w.clone(),
            optim: o.clone(),
            train_secs,
        },
    )?;
    if let Ok(rd) = std::fs::read_dir(out.join("checkpoints")) {
        for e in rd.flatten() {
            let name = format!("checkpoints/{}", e.file_name().to_string_lossy());
            if name != w && name != o {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adam_moments_hold_no_graph_and_memory_stays_flat() {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let w = vb.get((64, 64), "w").unwrap();
        let mut adam = Adam::new(named_vars(&vm)).unwrap();
        for _ in 0..3 {
            let loss = w.sqr().unwrap().sum_all().unwrap();
            let grads = loss.backward().unwrap();
            adam.step(&grads, 1e-2).unwrap();
        }
        // a moment that tracked its op would chain every step's gradients together
        assert!(adam.m.iter().chain(&adam.v).all(|t| !t.track_op()));
    }
}
