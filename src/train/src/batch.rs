//! Training batches: the data split into training and validation pairs, random crops with
//! per-view photometric augmentation drawn from a per-step random stream, and planes as tensors.
//! The stream of step k is derived from (seed, k) alone, so a resumed run needs no RNG state.

use crate::config::TrainConfig;
use crate::error::{Error, Result};
use candle_core::{Device, Tensor};
use cbem_core::dataset::augment::{draw_vshift, random_crop, vertical_shift, PhotometricAug};
use cbem_core::dataset::{list_pairs, load_sample, Format, StereoSample};
use cbem_core::plane::Plane;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;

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

/// Stacks planes of one size into a [N, 1, H, W] tensor.
pub fn planes_to_tensor(planes: &[&Plane], dev: &Device) -> Result<Tensor> {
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

/// The random stream of step `step` of a run seeded with `seed`.
pub fn step_rng(seed: u64, step: usize) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ step as u64)
}

/// Which crops of a batch bring their ground truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GroundTruth {
    /// None: the views alone.
    Skip,
    /// Every pair must have it (supervised training); a pair without it is an error.
    Required {
        /// Values outside [-dmax, dmax) are masked out.
        dmax: f32,
    },
    /// The pairs that have it bring it; the others get an all-invalid mask (the supervised term
    /// of a mixed labelled and unlabelled folder).
    WhereKnown {
        /// Values outside [-dmax, dmax) are masked out.
        dmax: f32,
    },
}

/// A batch of augmented random crops for one step.
pub fn make_batch(
    data: &TrainData,
    cfg: &TrainConfig,
    step: usize,
    dev: &Device,
) -> Result<(Tensor, Tensor)> {
    let (l, r, _) = make_batch_gt(data, cfg, step, dev, GroundTruth::Skip)?;
    Ok((l, r))
}

/// [`make_batch`] plus, unless `gt` is [`GroundTruth::Skip`], the crops' ground truth and its
/// validity mask (finite, not -999, inside [-dmax, dmax)) as [B, 1, H, W] tensors. The crops and
/// augmentation are the same whatever `gt` asks.
#[allow(clippy::type_complexity)]
pub fn make_batch_gt(
    data: &TrainData,
    cfg: &TrainConfig,
    step: usize,
    dev: &Device,
    gt: GroundTruth,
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
        if cfg.vshift > 0.0 {
            // drawn only when asked, so that runs without it keep their random stream
            vertical_shift(&mut s.right, draw_vshift(cfg.vshift, &mut rng));
        }
        let (dmax, known) = match gt {
            GroundTruth::Skip => (None, None),
            GroundTruth::Required { dmax } => (
                Some(dmax),
                Some(s.disp.as_ref().ok_or_else(|| Error::NoGroundTruth {
                    pair: s.name.clone(),
                })?),
            ),
            GroundTruth::WhereKnown { dmax } => (Some(dmax), s.disp.as_ref()),
        };
        if let Some(dmax) = dmax {
            push_gt(known, s.left.data.len(), dmax, &mut gts, &mut valid);
        }
        lefts.push(s.left);
        rights.push(s.right);
    }
    let l = planes_to_tensor(&lefts.iter().collect::<Vec<_>>(), dev)?;
    let r = planes_to_tensor(&rights.iter().collect::<Vec<_>>(), dev)?;
    let gt = if gt != GroundTruth::Skip {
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

/// Appends one crop's ground truth and validity (0 everywhere without ground truth).
fn push_gt(known: Option<&Plane>, n: usize, dmax: f32, gts: &mut Vec<f32>, valid: &mut Vec<f32>) {
    let Some(plane) = known else {
        gts.extend(std::iter::repeat_n(0.0, n));
        valid.extend(std::iter::repeat_n(0.0, n));
        return;
    };
    for &g in &plane.data {
        let ok = cbem_core::metrics::gt_valid(g, -dmax, dmax);
        gts.push(if ok { g } else { 0.0 });
        valid.push(if ok { 1f32 } else { 0.0 });
    }
}
