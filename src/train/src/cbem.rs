//! CBEM (SPEC §5): a small 2-D network that predicts, per pixel, whether the frozen core model's
//! disparity is wrong by more than 1 px, from the left-right reconstruction error E_LR and the
//! core's own uncertainty sigma. Also its supervised training on a few labelled pairs of another
//! domain, its ONNX export (`cbem.onnx`) and its evaluation (AUROC against the core's sigma).
//!
//! Inputs, both at full resolution, [B, 1, H, W]:
//! - E_LR = |W(Ir, d) - Il|: the right view warped by the core's left disparity with linear
//!   interpolation along x ([`ops::warp_features`] with one hypothesis; samples that fall outside
//!   the image count as 0, so there E_LR is the left intensity itself, a cue for pixels whose match
//!   left the view), minus the left view, on the [0, 1] intensities. There is one band, so the
//!   mean over channels of SPEC §5 is the identity.
//! - sigma / [`CbemConfig::sigma_scale`]: the core's sigma in pixels divided by a fixed scale
//!   (4 px) rather than by dmax, so that the input means the same thing for models of any range
//!   and is O(1) where it matters (sigma of 0.5 to a few px separates right from wrong).

use crate::error::{Error, Result};
use crate::train::{
    checkpoint, files, load_run, named_vars, plane_tensor, planes_to_tensor, read_json,
    save_tensors, seeded_init, step_rng, tensor_plane, truncate_log, var_tensors, write_json, Adam,
    Latest,
};
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use cbem_core::data::dataset::{list_pairs, load_sample, Format, StereoSample};
use cbem_core::data::raster::Plane;
use cbem_core::fsutil;
use cbem_core::manifest::{sha256_file, FileEntry, Manifest};
use cbem_core::metrics::gt_valid;
use cbem_export::{Dim, GraphBuilder};
use cbem_nn::model::CoreModel;
use cbem_nn::nn::{self, act, Act, Conv2d, Emit, EmitResult};
use cbem_nn::ops;
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Name of the CBEM graph inside a model folder.
pub const CBEM_ONNX: &str = cbem_core::contract::files::CBEM_ONNX;
/// Final CBEM weights inside a CBEM run folder.
pub const CBEM_WEIGHTS: &str = cbem_core::contract::files::CBEM_WEIGHTS;
/// Names of the CBEM graph's inputs, in order.
pub const INPUTS: [&str; 4] = cbem_core::contract::CBEM_INPUTS;
/// Name of the CBEM graph's output.
pub const OUTPUT: &str = cbem_core::contract::CBEM_OUTPUT;

/// H and W are padded to a multiple of this inside the network: the encoders halve the size and
/// each hourglass halves it twice more, and the way back up must land on the same sizes.
const SIZE_MULTIPLE: usize = cbem_core::contract::CBEM_SIZE_MULTIPLE;

/// Architecture of CBEM.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CbemConfig {
    /// Preset this configuration came from.
    pub preset: String,
    /// Width of each input's encoder (full resolution, then 1/2).
    pub enc_channels: usize,
    /// Width of the hourglasses at 1/2 (2x at 1/4, 4x at 1/8).
    pub hg_channels: usize,
    /// Number of cascaded 2-D hourglasses (SPEC §5: two).
    pub hourglasses: usize,
    /// The core's sigma (pixels) is divided by this before it enters the network.
    pub sigma_scale: f32,
}

impl CbemConfig {
    /// Named presets: `tiny` (about 48 k weights; its 300 default steps at crops of 128 take
    /// about 30 s on 2 CPU cores) and `small` (about 190 k weights, roughly 3x slower per step).
    pub fn preset(name: &str) -> Result<Self> {
        let (enc, hg) = match name {
            "tiny" => (4, 8),
            "small" => (8, 16),
            _ => {
                return Err(Error::Invalid(format!(
                    "unknown CBEM preset {name:?} (expected tiny or small)"
                )))
            }
        };
        Ok(CbemConfig {
            preset: name.into(),
            enc_channels: enc,
            hg_channels: hg,
            hourglasses: 2,
            sigma_scale: 4.0,
        })
    }
}

/// Schedule of CBEM training.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CbemTrainConfig {
    /// Optimizer steps.
    pub steps: usize,
    /// Steps between checkpoints.
    pub steps_per_epoch: usize,
    /// Random crop side (any size: CBEM pads internally; pairs smaller than it shrink the crop of
    /// every batch to the smallest pair).
    pub crop: usize,
    /// Crops per step.
    pub batch: usize,
    /// Adam learning rate (constant; the paper's 1e-3).
    pub lr: f64,
    /// Seed of the initial weights and of the crops.
    pub seed: u64,
    /// The positive-class weight of the BCE is negatives / positives of each batch, clamped to
    /// [1 / max_pos_weight, max_pos_weight]: wrong pixels are a minority whose share varies
    /// a lot between crops, and an unclamped ratio from a crop with a handful of them would
    /// give those few pixels the weight of the whole batch.
    pub max_pos_weight: f32,
}

impl CbemTrainConfig {
    /// The schedule of a preset (the same for tiny and small).
    pub fn preset(_name: &str) -> Self {
        CbemTrainConfig {
            steps: 300,
            steps_per_epoch: 100,
            crop: 128,
            batch: 4,
            lr: 1e-3,
            seed: 0,
            max_pos_weight: 20.0,
        }
    }
}

/// Everything a CBEM run needs to be reproduced; saved as `config.json` in its folder.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CbemRunConfig {
    /// CBEM's architecture.
    pub cbem: CbemConfig,
    /// Its schedule.
    pub train: CbemTrainConfig,
    /// The frozen core's run folder (as given, relative to the working directory).
    pub core: PathBuf,
    /// The labelled training pairs.
    pub labelled: PathBuf,
    /// Their layout.
    pub format: String,
}

/// The CBEM network; weights under the VarBuilder paths "cbem.*".
#[derive(Debug, Clone)]
pub struct CbemModel {
    cfg: CbemConfig,
    enc_e: (Act<Conv2d>, Act<Conv2d>),
    enc_s: (Act<Conv2d>, Act<Conv2d>),
    fuse: Act<Conv2d>,
    hourglasses: Vec<nn::Hourglass2d>,
    head: Conv2d,
}

impl CbemModel {
    /// Builds the network under `vb.pp("cbem")`.
    pub fn new(vb: VarBuilder, cfg: &CbemConfig) -> candle_core::Result<Self> {
        let vb = vb.pp("cbem");
        let (c, h) = (cfg.enc_channels, cfg.hg_channels);
        // one encoder per input: conv 3x3 at full resolution, then stride 2 to 1/2
        let enc = |name: &str| -> candle_core::Result<(Act<Conv2d>, Act<Conv2d>)> {
            Ok((
                act(nn::conv2d(vb.pp(format!("{name}.conv0")), 1, c, 3, 1)?),
                act(nn::conv2d(vb.pp(format!("{name}.conv1")), c, c, 3, 2)?),
            ))
        };
        Ok(CbemModel {
            cfg: cfg.clone(),
            enc_e: enc("enc_elr")?,
            enc_s: enc("enc_sigma")?,
            fuse: act(nn::conv2d(vb.pp("fuse"), 2 * c, h, 3, 1)?),
            hourglasses: (0..cfg.hourglasses)
                .map(|i| nn::hourglass2d(vb.pp(format!("hg{i}")), h))
                .collect::<candle_core::Result<_>>()?,
            head: nn::conv2d(vb.pp("head"), h, 1, 1, 1)?,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &CbemConfig {
        &self.cfg
    }

    /// E_LR = |W(Ir, d) - Il| for [B, 1, H, W] views in [0, 1] and the left disparity (pixels).
    pub fn e_lr(left: &Tensor, right: &Tensor, disp: &Tensor) -> candle_core::Result<Tensor> {
        ops::warp_features(right, disp)?
            .squeeze(2)?
            .sub(left)?
            .abs()
    }

    /// E_LR and the core's sigma (pixels), both [B, 1, H, W] of any size -> the logit of
    /// "the core's disparity is off by more than 1 px", [B, 1, H, W].
    pub fn forward(&self, e_lr: &Tensor, sigma: &Tensor) -> candle_core::Result<Tensor> {
        let (_, _, h, w) = e_lr.dims4()?;
        let e = ops::pad_to_multiple(e_lr, SIZE_MULTIPLE)?;
        let s = ops::pad_to_multiple(sigma, SIZE_MULTIPLE)?;
        let mut x = self.stem(&e, &s)?;
        for hg in &self.hourglasses {
            x = hg.forward(&x)?;
        }
        let logit = self.head.forward(&x)?;
        ops::upsample_bilinear(&logit, 2)?
            .narrow(2, 0, h)?
            .narrow(3, 0, w)
    }

    /// The two encoders, their concatenation and the fusing conv: E_LR and sigma (pixels), both
    /// already padded to a multiple of 8 -> [B, hg_channels, H/2, W/2]. Public so that this part,
    /// which has only Conv, LeakyRelu, Mul and Concat, can be checked against candle-onnx too.
    pub fn stem(&self, e_lr: &Tensor, sigma: &Tensor) -> candle_core::Result<Tensor> {
        let s = (sigma * (1.0 / self.cfg.sigma_scale) as f64)?;
        let fe = self.enc_e.1.forward(&self.enc_e.0.forward(e_lr)?)?;
        let fs = self.enc_s.1.forward(&self.enc_s.0.forward(&s)?)?;
        self.fuse.forward(&Tensor::cat(&[&fe, &fs], 1)?)
    }

    /// ONNX emission of [`CbemModel::stem`].
    pub fn emit_stem(&self, g: &mut GraphBuilder, e_lr: &str, sigma: &str) -> EmitResult {
        let s = g.mul_scalar(sigma, 1.0 / self.cfg.sigma_scale);
        let t = self.enc_e.0.emit(g, e_lr)?;
        let fe = self.enc_e.1.emit(g, &t)?;
        let t = self.enc_s.0.emit(g, &s)?;
        let fs = self.enc_s.1.emit(g, &t)?;
        let cat = g.concat(&[&fe, &fs], 1);
        self.fuse.emit(g, &cat)
    }

    /// The score sigmoid(logit) from the views and the core's outputs: what `cbem.onnx` computes.
    pub fn score(
        &self,
        left: &Tensor,
        right: &Tensor,
        disp: &Tensor,
        sigma: &Tensor,
    ) -> candle_core::Result<Tensor> {
        let e = Self::e_lr(left, right, disp)?;
        candle_nn::ops::sigmoid(&self.forward(&e, sigma)?)
    }

    /// Emits E_LR from graph values `left`, `right`, `disparity` ([N, 1, H, W]).
    pub fn emit_e_lr(g: &mut GraphBuilder, left: &str, right: &str, disp: &str) -> String {
        let wr = ops::emit_warp_features(g, right, disp, 1, 1);
        let wr = g.squeeze(&wr, &[2]);
        let d = g.sub(&wr, left);
        g.node("Abs", &[&d], vec![])
    }

    /// Emits [`CbemModel::forward`] on graph values `e_lr` and `sigma`; returns the logit.
    pub fn emit(&self, g: &mut GraphBuilder, e_lr: &str, sigma: &str) -> EmitResult {
        let e = ops::emit_pad_to_multiple(g, e_lr, SIZE_MULTIPLE);
        let s = ops::emit_pad_to_multiple(g, sigma, SIZE_MULTIPLE);
        let mut x = self.emit_stem(g, &e, &s)?;
        for hg in &self.hourglasses {
            x = hg.emit(g, &x)?;
        }
        let logit = self.head.emit(g, &x)?;
        let up = ops::emit_upsample_bilinear(g, &logit, 2);
        Ok(ops::emit_crop_like(g, &up, e_lr))
    }

    /// The CBEM graph: inputs `left`, `right` (the views as the core gets them, [0, 1]),
    /// `disparity`, `sigma` (the core graph's outputs), all f32 [N, 1, H, W] of any H and W;
    /// output `score` f32 [N, 1, H, W] in (0, 1), higher = more likely off by more than 1 px.
    ///
    /// A graph of its own rather than one combined with the core: a runner can compute the score
    /// on tiles of the core's (already stitched) output with its own tiling, and model folders
    /// without CBEM keep the unchanged `core.onnx` contract. E_LR is computed inside the graph
    /// (the same GatherElements linear warp as the cascade's feature warp), so the runner feeds
    /// only what it already has.
    pub fn to_onnx(&self) -> cbem_export::Result<cbem_export::candle_onnx::onnx::ModelProto> {
        let mut g = GraphBuilder::new("cbem-score");
        let dims: Vec<Dim> = vec!["N".into(), 1.into(), "H".into(), "W".into()];
        let names: Vec<String> = INPUTS.iter().map(|n| g.input(n, &dims)).collect();
        g.push_scope("e_lr");
        let e = Self::emit_e_lr(&mut g, &names[0], &names[1], &names[2]);
        g.pop_scope();
        g.push_scope("cbem");
        let logit = self.emit(&mut g, &e, &names[3])?;
        let score = g.node("Sigmoid", &[&logit], vec![]);
        g.pop_scope();
        g.output(&score, OUTPUT, &dims);
        Ok(g.finish(env!("CARGO_PKG_VERSION")))
    }
}

/// Builds CBEM and its variables.
pub fn build_cbem(cfg: &CbemConfig) -> Result<(VarMap, CbemModel)> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let m = CbemModel::new(vb, cfg)?;
    Ok((vm, m))
}

/// Loads a CBEM run (final weights, else the newest checkpoint).
pub fn load_cbem_run(run: &Path) -> Result<(CbemRunConfig, VarMap, CbemModel)> {
    let rc: CbemRunConfig = read_json(&run.join(files::CONFIG))?;
    let (mut vm, m) = build_cbem(&rc.cbem)?;
    let final_w = run.join(CBEM_WEIGHTS);
    let weights = if final_w.is_file() {
        final_w
    } else {
        let latest: Latest = read_json(&run.join(files::LATEST))?;
        run.join(latest.weights)
    };
    vm.load(&weights)
        .map_err(|e| Error::Invalid(format!("{}: {e}", weights.display())))?;
    Ok((rc, vm, m))
}

/// One labelled pair with the frozen core's outputs on the whole image.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// Pair name.
    pub name: String,
    /// E_LR of the core's disparity.
    pub e_lr: Plane,
    /// The core's sigma, pixels.
    pub sigma: Plane,
    /// The core's disparity, pixels.
    pub disp: Plane,
    /// Ground truth.
    pub gt: Plane,
}

/// Runs the frozen core on whole pairs (no gradients are kept: its outputs are detached) and
/// computes E_LR; pairs without ground truth are an error.
pub fn prepare(core: &CoreModel, samples: &[StereoSample]) -> Result<Vec<Prepared>> {
    let dev = Device::Cpu;
    samples
        .iter()
        .map(|s| {
            let gt = s
                .disp
                .clone()
                .ok_or_else(|| Error::Invalid(format!("{}: no ground truth", s.name)))?;
            let l = plane_tensor(&s.left, &dev)?;
            let r = plane_tensor(&s.right, &dev)?;
            let out = core.forward(&l, &r)?;
            let d = out.disp.detach();
            let e = CbemModel::e_lr(&l, &r, &d)?;
            Ok(Prepared {
                name: s.name.clone(),
                e_lr: tensor_plane(&e)?,
                sigma: tensor_plane(&out.sigma.detach())?,
                disp: tensor_plane(&d)?,
                gt,
            })
        })
        .collect()
}

/// Per-pixel BCE weights of a batch: (a, b) with loss = sum(a softplus(-z) + b softplus(z)) /
/// valid pixels; a = pos_weight on wrong valid pixels, b = 1 on right valid pixels, both 0 on
/// invalid ground truth. Returns (a, b, valid count, pos_weight, positives).
fn bce_weights(
    disp: &[f32],
    gt: &[f32],
    dmax: f32,
    max_pw: f32,
) -> (Vec<f32>, Vec<f32>, usize, f32, usize) {
    let mut pos = vec![0f32; gt.len()];
    let mut neg = vec![0f32; gt.len()];
    let (mut np, mut nn) = (0usize, 0usize);
    for i in 0..gt.len() {
        if !gt_valid(gt[i], -dmax, dmax) {
            continue;
        }
        if (gt[i] - disp[i]).abs() > 1.0 || !disp[i].is_finite() {
            pos[i] = 1.0;
            np += 1;
        } else {
            neg[i] = 1.0;
            nn += 1;
        }
    }
    let pw = if np == 0 || nn == 0 {
        1.0
    } else {
        (nn as f32 / np as f32).clamp(1.0 / max_pw, max_pw)
    };
    for p in &mut pos {
        *p *= pw;
    }
    (pos, neg, np + nn, pw, np)
}

/// log(1 + e^z), stable for large |z|.
fn softplus(z: &Tensor) -> candle_core::Result<Tensor> {
    z.relu()? + (z.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// The weighted BCE of logits `z` against the labels of a batch (see [`CbemTrainConfig`]).
/// Returns (loss, pos_weight, fraction of wrong pixels).
pub fn bce_loss(
    z: &Tensor,
    disp: &[f32],
    gt: &[f32],
    dmax: f32,
    max_pw: f32,
) -> Result<(Tensor, f32, f32)> {
    let (a, b, n, pw, np) = bce_weights(disp, gt, dmax, max_pw);
    let shape = z.shape().clone();
    let a = Tensor::from_vec(a, &shape, z.device())?;
    let b = Tensor::from_vec(b, &shape, z.device())?;
    let sum = ((a * softplus(&z.neg()?)?)? + (b * softplus(z)?)?)?.sum_all()?;
    let loss = (sum / n.max(1) as f64)?;
    Ok((loss, pw, np as f32 / n.max(1) as f32))
}

/// Options of [`train_cbem`] outside the reproducible configuration.
pub struct CbemTrainOptions {
    /// Run folder.
    pub out: PathBuf,
    /// Continue from the newest checkpoint in `out`.
    pub resume: bool,
    /// Stop at the first checkpoint at or after this many steps.
    pub stop_at: Option<usize>,
}

/// What a call of [`train_cbem`] achieved.
#[derive(Debug, Clone)]
pub struct CbemTrainSummary {
    /// Steps completed so far.
    pub steps_done: usize,
    /// Whether the schedule is complete (final weights written).
    pub finished: bool,
    /// Final weights, or the newest checkpoint's.
    pub weights: PathBuf,
    /// Mean loss of the last (up to) 20 steps of this session.
    pub last_loss: f32,
}

/// A batch of random crops (the same window of every plane of a pair): (e_lr, sigma) tensors
/// and the flat disparity and ground truth for the labels.
fn cbem_batch(
    data: &[Prepared],
    tc: &CbemTrainConfig,
    step: usize,
) -> Result<(Tensor, Tensor, Vec<f32>, Vec<f32>)> {
    let mut rng = step_rng(tc.seed, step);
    let (mut es, mut ss, mut ds, mut gs) = (vec![], vec![], vec![], vec![]);
    // one crop size for the whole batch, even where some pairs are smaller than the crop
    let cw = data.iter().map(|p| p.e_lr.width).fold(tc.crop, usize::min);
    let ch = data.iter().map(|p| p.e_lr.height).fold(tc.crop, usize::min);
    for _ in 0..tc.batch {
        let p = &data[rng.random_range(0..data.len())];
        let (w, h) = (p.e_lr.width, p.e_lr.height);
        let x0 = rng.random_range(0..=w - cw);
        let y0 = rng.random_range(0..=h - ch);
        es.push(p.e_lr.crop(x0, y0, cw, ch));
        ss.push(p.sigma.crop(x0, y0, cw, ch));
        ds.extend(p.disp.crop(x0, y0, cw, ch).data);
        gs.extend(p.gt.crop(x0, y0, cw, ch).data);
    }
    let dev = Device::Cpu;
    let e = planes_to_tensor(&es.iter().collect::<Vec<_>>(), &dev)?;
    let s = planes_to_tensor(&ss.iter().collect::<Vec<_>>(), &dev)?;
    Ok((e, s, ds, gs))
}

/// Loads every pair of a labelled folder.
pub fn load_labelled(dir: &Path, format: Format) -> Result<Vec<StereoSample>> {
    Ok(list_pairs(dir, format)?
        .iter()
        .map(load_sample)
        .collect::<cbem_core::Result<_>>()?)
}

/// Trains CBEM with the core of `rc.core` frozen (or continues with `opts.resume`): weighted BCE
/// on random crops, Adam at a constant rate, a checkpoint every `steps_per_epoch` steps in the
/// core trainer's format, a JSONL log.
pub fn train_cbem(rc: &CbemRunConfig, opts: &CbemTrainOptions) -> Result<CbemTrainSummary> {
    let tc = &rc.train;
    if tc.crop < SIZE_MULTIPLE || tc.batch == 0 || tc.steps_per_epoch == 0 {
        return Err(Error::Invalid(
            "need crop >= 8, batch >= 1, steps per epoch >= 1".into(),
        ));
    }
    let out = &opts.out;
    std::fs::create_dir_all(out.join("checkpoints")).map_err(|e| Error::io(out, e))?;
    let (_, _, core) = load_run(&rc.core)?;
    let dmax = core.config().dmax;
    let samples = load_labelled(&rc.labelled, rc.format.parse()?)?;
    if samples.is_empty() {
        return Err(Error::Invalid(format!(
            "{}: no labelled pairs",
            rc.labelled.display()
        )));
    }
    let data = prepare(&core, &samples)?;
    drop(core);
    // `load` and `seeded_init` set the variables in place, which the model reads
    let (mut vm, model) = build_cbem(&rc.cbem)?;
    let latest_path = out.join(files::LATEST);
    let log_path = out.join(files::LOG);
    let mut start = 0;
    let mut secs = 0f64;
    let mut adam;
    if opts.resume && latest_path.is_file() {
        let saved: CbemRunConfig = read_json(&out.join(files::CONFIG))?;
        if saved.cbem != rc.cbem {
            return Err(Error::Invalid(
                "--resume: the CBEM configuration differs from the run's".into(),
            ));
        }
        let latest: Latest = read_json(&latest_path)?;
        vm.load(out.join(&latest.weights))?;
        adam = Adam::new(named_vars(&vm))?;
        adam.load_state(&out.join(&latest.optim))?;
        start = latest.step;
        secs = latest.train_secs;
        truncate_log(&log_path, start)?;
    } else {
        if latest_path.is_file() {
            return Err(Error::Invalid(format!(
                "{} already holds a run; pass --resume to continue it or choose another --out",
                out.display()
            )));
        }
        seeded_init(&vm, tc.seed)?;
        adam = Adam::new(named_vars(&vm))?;
        let _ = std::fs::remove_file(&log_path);
    }
    write_json(&out.join(files::CONFIG), rc)?;
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(|e| Error::io(&log_path, e))?;
    let t0 = Instant::now();
    let secs_before = secs;
    let mut recent = Vec::new();
    for step in start..tc.steps {
        let (e, s, d, g) = cbem_batch(&data, tc, step)?;
        let z = model.forward(&e, &s)?;
        let (loss, pw, pos) = bce_loss(&z, &d, &g, dmax, tc.max_pos_weight)?;
        let lv = loss.to_scalar::<f32>()?;
        if !lv.is_finite() {
            return Err(Error::Invalid(format!(
                "CBEM loss became {lv} at step {step}"
            )));
        }
        let grads = loss.backward()?;
        adam.step(&grads, tc.lr)?;
        recent.push(lv);
        let line = serde_json::json!({"kind": "train", "step": step + 1, "loss": lv, "pos_weight": pw, "wrong_fraction": pos, "lr": tc.lr});
        writeln!(log, "{line}").map_err(|e| Error::io(&log_path, e))?;
        let done = step + 1;
        if done % tc.steps_per_epoch == 0 || done == tc.steps {
            log.flush().map_err(|e| Error::io(&log_path, e))?;
            secs = secs_before + t0.elapsed().as_secs_f64();
            checkpoint(out, &vm, &adam, done, secs)?;
            if done < tc.steps && opts.stop_at.is_some_and(|s| done >= s) {
                let latest: Latest = read_json(&latest_path)?;
                return Ok(CbemTrainSummary {
                    steps_done: done,
                    finished: false,
                    weights: out.join(latest.weights),
                    last_loss: mean_tail(&recent),
                });
            }
        }
    }
    let w = out.join(CBEM_WEIGHTS);
    save_tensors(&w, &var_tensors(&vm))?;
    Ok(CbemTrainSummary {
        steps_done: tc.steps,
        finished: true,
        weights: w,
        last_loss: mean_tail(&recent),
    })
}

fn mean_tail(v: &[f32]) -> f32 {
    let t = &v[v.len().saturating_sub(20)..];
    t.iter().sum::<f32>() / t.len().max(1) as f32
}

/// The run a model folder was exported from, when it is a fine-tuning run made under the CBEM
/// run `cbem_run` (same folder after canonicalisation).
fn finetuned_core(m: &Manifest, cbem_run: &Path) -> Option<PathBuf> {
    let run = PathBuf::from(m.provenance["run"].as_str()?);
    let cfg: crate::finetune::FinetuneRunConfig = read_json(&run.join(files::CONFIG)).ok()?;
    let same =
        std::fs::canonicalize(&cfg.cbem_run).ok()? == std::fs::canonicalize(cbem_run).ok()?;
    same.then_some(run)
}

/// Error-score quality of CBEM next to the core's raw sigma on a labelled set, pooled over all
/// valid pixels of all pairs.
#[derive(Debug, Clone, Serialize)]
pub struct CbemEval {
    /// Pairs evaluated.
    pub pairs: usize,
    /// Fraction of valid pixels whose core disparity is off by more than 1 px.
    pub bad1: f64,
    /// AUROC of the CBEM score for that event.
    pub auroc_cbem: Option<f64>,
    /// AUROC of the core's sigma (the baseline).
    pub auroc_sigma: Option<f64>,
}

/// Runs the core and CBEM on whole labelled pairs and computes [`CbemEval`].
pub fn evaluate(core: &CoreModel, cbem: &CbemModel, samples: &[StereoSample]) -> Result<CbemEval> {
    let dmax = core.config().dmax;
    let data = prepare(core, samples)?;
    let dev = Device::Cpu;
    let (mut score, mut sigma, mut pred, mut gt) = (vec![], vec![], vec![], vec![]);
    for p in &data {
        let e = plane_tensor(&p.e_lr, &dev)?;
        let s = plane_tensor(&p.sigma, &dev)?;
        let z = cbem.forward(&e, &s)?;
        score.extend(
            candle_nn::ops::sigmoid(&z)?
                .flatten_all()?
                .to_vec1::<f32>()?,
        );
        sigma.extend_from_slice(&p.sigma.data);
        pred.extend_from_slice(&p.disp.data);
        gt.extend_from_slice(&p.gt.data);
    }
    let mut st = cbem_core::metrics::DispStats::default();
    st.accumulate(&pred, &gt, -dmax, dmax);
    Ok(CbemEval {
        pairs: data.len(),
        bad1: st.bad1(),
        auroc_cbem: cbem_core::metrics::auroc(&score, &pred, &gt, -dmax, dmax),
        auroc_sigma: cbem_core::metrics::auroc(&sigma, &pred, &gt, -dmax, dmax),
    })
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
    let wfile = m.weights.as_ref().ok_or_else(|| {
        Error::Invalid(format!(
            "{}: model.json lists no core weights to check the CBEM run's core against",
            model_dir.display()
        ))
    })?;
    let shipped = candle_core::safetensors::load(model_dir.join(&wfile.file), &Device::Cpu)?;
    // The folder's core is the one CBEM was trained on, or a fine-tuning of it under this very
    // CBEM run (step 3 of the routine), named by the export's provenance.
    let core_run = finetuned_core(&m, run).unwrap_or(rc.core.clone());
    let (_, core_vm, _) = load_run(&core_run)?;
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
        return Err(Error::Invalid(format!(
            "{}: its core weights differ from those of {}, the core CBEM was trained on (or \
             fine-tuned under it)",
            model_dir.display(),
            core_run.display()
        )));
    }
    let proto = model
        .to_onnx()
        .map_err(|e| Error::Invalid(format!("CBEM ONNX export: {e}")))?;
    let path = model_dir.join(CBEM_ONNX);
    fsutil::write_atomic(&path, &cbem_export::encode(&proto))?;
    let latest: Option<Latest> = read_json(&run.join(files::LATEST)).ok();
    m.cbem = Some(FileEntry {
        file: CBEM_ONNX.into(),
        sha256: sha256_file(&path)?,
    });
    let entry = serde_json::json!({
        "run": run.display().to_string(),
        "core_run": rc.core.display().to_string(),
        "labelled": rc.labelled.display().to_string(),
        "steps": latest.map(|l| l.step),
        "config": serde_json::to_value(&rc).unwrap_or_default(),
        "inputs": INPUTS, "output": OUTPUT,
    });
    if !m.provenance.is_object() {
        m.provenance = serde_json::json!({});
    }
    m.provenance["cbem"] = entry;
    m.save(model_dir)?;
    Ok(m)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn forward_keeps_odd_sizes_and_names_weights_under_cbem() {
        let (vm, m) = build_cbem(&CbemConfig::preset("tiny").unwrap()).unwrap();
        seeded_init(&vm, 1).unwrap();
        let dev = Device::Cpu;
        let e = Tensor::rand(0f32, 1., (2, 1, 37, 53), &dev).unwrap();
        let s = Tensor::rand(0f32, 4., (2, 1, 37, 53), &dev).unwrap();
        let z = m.forward(&e, &s).unwrap();
        assert_eq!(z.dims(), &[2, 1, 37, 53]);
        let names: Vec<String> = named_vars(&vm).into_iter().map(|(k, _)| k).collect();
        assert!(names.iter().all(|n| n.starts_with("cbem.")), "{names:?}");
        assert!(
            names.iter().any(|n| n == "cbem.hg1.up6.weight"),
            "{names:?}"
        );
    }

    #[test]
    fn e_lr_is_zero_for_the_true_shift_inside_the_image() {
        let dev = Device::Cpu;
        let right: Vec<f32> = (0..20)
            .map(|i| (i as f32 * 0.3).sin() * 0.5 + 0.5)
            .collect();
        let left: Vec<f32> = (0..20)
            .map(|x| if x >= 3 { right[x - 3] } else { 0.3 })
            .collect();
        let l = Tensor::from_vec(left.clone(), (1, 1, 1, 20), &dev).unwrap();
        let r = Tensor::from_vec(right, (1, 1, 1, 20), &dev).unwrap();
        let d = Tensor::full(3f32, (1, 1, 1, 20), &dev).unwrap();
        let e: Vec<f32> = CbemModel::e_lr(&l, &r, &d)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(e[3..].iter().all(|v| v.abs() < 1e-6), "{e:?}");
        // outside the right view the warp reads zeros: E_LR is the left intensity
        assert!((e[0] - 0.3).abs() < 1e-6);
    }

    #[test]
    fn bce_weights_balance_the_classes_and_skip_invalid_pixels() {
        let disp = [0.0f32; 6];
        let gt = [0.0, 0.5, 3.0, -999.0, 0.2, 0.1];
        let (a, b, n, pw, np) = bce_weights(&disp, &gt, 32.0, 20.0);
        assert_eq!((n, np), (5, 1));
        assert_eq!(pw, 4.0);
        assert_eq!(a, vec![0., 0., 4., 0., 0., 0.]);
        assert_eq!(b, vec![1., 1., 0., 0., 1., 1.]);
        // clamped, and 1 when a class is missing
        let gt2 = [0.0, 0.0, 0.0, 0.0, 0.0, 9.0];
        assert_eq!(bce_weights(&disp, &gt2, 32.0, 2.0).3, 2.0);
        assert_eq!(bce_weights(&disp, &[0.0; 6], 32.0, 20.0).3, 1.0);
    }

    #[test]
    fn batches_of_pairs_smaller_than_the_crop_share_one_size() {
        let pair = |w: usize, h: usize| Prepared {
            name: format!("{w}x{h}"),
            e_lr: Plane::filled(w, h, 0.1),
            sigma: Plane::filled(w, h, 1.0),
            disp: Plane::filled(w, h, 0.0),
            gt: Plane::filled(w, h, 0.5),
        };
        let data = [pair(50, 30), pair(20, 60)];
        let tc = CbemTrainConfig {
            crop: 32,
            batch: 3,
            ..CbemTrainConfig::preset("tiny")
        };
        let (e, s, d, g) = cbem_batch(&data, &tc, 0).unwrap();
        assert_eq!(e.dims(), &[3, 1, 30, 20]);
        assert_eq!(s.dims(), e.dims());
        assert_eq!((d.len(), g.len()), (3 * 600, 3 * 600));
    }

    #[test]
    fn bce_loss_matches_the_closed_form() {
        let dev = Device::Cpu;
        let z = Tensor::new(&[[[[2.0f32, -1.0, 30.0, -40.0]]]], &dev).unwrap();
        let disp = [0.0f32; 4];
        let gt = [5.0, 0.0, 0.0, 5.0]; // wrong, right, right, wrong
        let (l, pw, frac) = bce_loss(&z, &disp, &gt, 32.0, 20.0).unwrap();
        assert_eq!((pw, frac), (1.0, 0.5));
        let sp = |x: f64| (1.0 + x.exp()).ln();
        let want = (sp(-2.0) + sp(-1.0) + 30.0 + 40.0) / 4.0;
        let got = l.to_scalar::<f32>().unwrap() as f64;
        assert!((got - want).abs() < 1e-4, "{got} vs {want}");
    }
}
