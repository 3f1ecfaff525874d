//! Validation of the core on whole held-out pairs: the unsupervised loss, and the disparity
//! metrics where the pairs have ground truth.

use crate::batch::{plane_tensor, tensor_plane};
use crate::config::TrainConfig;
use crate::core_training::loss::forward_loss;
use crate::error::Result;
use candle_core::Device;
use cbem_core::dataset::augment::center_crop;
use cbem_core::dataset::StereoSample;
use cbem_core::metrics::DispStats;
use cbem_nn::model::CoreModel;
use serde::Serialize;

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
