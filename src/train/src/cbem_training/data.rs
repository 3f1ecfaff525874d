//! CBEM's training data: labelled pairs with the frozen core's outputs on the whole image, and
//! random crops of them.

use crate::batch::{plane_tensor, planes_to_tensor, step_rng, tensor_plane};
use crate::cbem_training::config::CbemTrainConfig;
use crate::error::{Error, Result};
use candle_core::{Device, Tensor};
use cbem_core::dataset::{list_pairs, load_sample, Format, StereoSample};
use cbem_core::plane::Plane;
use cbem_nn::cbem::CbemModel;
use cbem_nn::model::CoreModel;
use rand::Rng;
use std::path::Path;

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
    /// Its left-right distance (pixels, [`CbemModel::lr_distance`]), for a CBEM with the
    /// left-right input.
    pub lr: Option<Plane>,
    /// Ground truth.
    pub gt: Plane,
}

/// Runs the frozen core on whole pairs (no gradients are kept: its outputs are detached) and
/// computes E_LR, and with `lr_input` the left-right distance (one more core run, on the
/// mirrored pair); pairs without ground truth are an error.
pub fn prepare(
    core: &CoreModel,
    samples: &[StereoSample],
    lr_input: bool,
) -> Result<Vec<Prepared>> {
    let dev = Device::Cpu;
    samples
        .iter()
        .map(|s| {
            let gt = s.disp.clone().ok_or_else(|| Error::NoGroundTruth {
                pair: s.name.clone(),
            })?;
            let l = plane_tensor(&s.left, &dev)?;
            let r = plane_tensor(&s.right, &dev)?;
            let out = core.forward(&l, &r)?;
            let d = out.disp.detach();
            let e = CbemModel::e_lr(&l, &r, &d)?;
            let lr = if lr_input {
                let rd = core.right_disparity(&l, &r)?;
                Some(tensor_plane(&CbemModel::lr_distance(&d, &rd)?)?)
            } else {
                None
            };
            Ok(Prepared {
                name: s.name.clone(),
                e_lr: tensor_plane(&e)?,
                sigma: tensor_plane(&out.sigma.detach())?,
                disp: tensor_plane(&d)?,
                lr,
                gt,
            })
        })
        .collect()
}

/// A batch of CBEM's inputs and labels.
pub struct CbemBatch {
    /// E_LR, [B, 1, h, w].
    pub e_lr: Tensor,
    /// The core's sigma, [B, 1, h, w].
    pub sigma: Tensor,
    /// The left-right distance, where the pairs carry it.
    pub lr: Option<Tensor>,
    /// The core's disparity, flat.
    pub disp: Vec<f32>,
    /// The ground truth, flat.
    pub gt: Vec<f32>,
}

/// A batch of random crops (the same window of every plane of a pair).
pub fn cbem_batch(data: &[Prepared], tc: &CbemTrainConfig, step: usize) -> Result<CbemBatch> {
    let mut rng = step_rng(tc.seed, step);
    let (mut es, mut ss, mut ls, mut ds, mut gs) = (vec![], vec![], vec![], vec![], vec![]);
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
        if let Some(lr) = &p.lr {
            ls.push(lr.crop(x0, y0, cw, ch));
        }
        ds.extend(p.disp.crop(x0, y0, cw, ch).data);
        gs.extend(p.gt.crop(x0, y0, cw, ch).data);
    }
    let dev = Device::Cpu;
    let stack = |v: &[Plane]| planes_to_tensor(&v.iter().collect::<Vec<_>>(), &dev);
    Ok(CbemBatch {
        e_lr: stack(&es)?,
        sigma: stack(&ss)?,
        lr: (!ls.is_empty()).then(|| stack(&ls)).transpose()?,
        disp: ds,
        gt: gs,
    })
}

/// Loads every pair of a labelled folder.
pub fn load_labelled(dir: &Path, format: Format) -> Result<Vec<StereoSample>> {
    Ok(list_pairs(dir, format)?
        .iter()
        .map(load_sample)
        .collect::<cbem_core::Result<_>>()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batches_of_pairs_smaller_than_the_crop_share_one_size() {
        let pair = |w: usize, h: usize| Prepared {
            name: format!("{w}x{h}"),
            e_lr: Plane::filled(w, h, 0.1),
            sigma: Plane::filled(w, h, 1.0),
            disp: Plane::filled(w, h, 0.0),
            lr: None,
            gt: Plane::filled(w, h, 0.5),
        };
        let data = [pair(50, 30), pair(20, 60)];
        let tc = CbemTrainConfig {
            crop: 32,
            batch: 3,
            ..CbemTrainConfig::preset("tiny")
        };
        let b = cbem_batch(&data, &tc, 0).unwrap();
        assert_eq!(b.e_lr.dims(), &[3, 1, 30, 20]);
        assert_eq!(b.sigma.dims(), b.e_lr.dims());
        assert!(b.lr.is_none());
        assert_eq!((b.disp.len(), b.gt.len()), (3 * 600, 3 * 600));
    }
}
