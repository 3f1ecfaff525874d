//! The fine-tuning's self-supervised loss (docs/DESIGN.md §5): where the frozen CBEM trusts the
//! final disparity (score < t), the coarser stages are pulled towards it.

use crate::batch::{plane_tensor, tensor_plane};
use crate::error::{Error, Result};
use candle_core::{DType, Device, Tensor};
use cbem_core::dataset::augment::center_crop;
use cbem_core::dataset::StereoSample;
use cbem_core::metrics::DispStats;
use cbem_nn::cbem::CbemModel;
use cbem_nn::loss;
use cbem_nn::model::{CoreModel, CoreOutput};

/// CBEM's trust mask [B, 1, H, W] (1 where score < `threshold`) for the core's final output;
/// a CBEM with the left-right input gets the core's right-view disparity too.
pub fn trust_mask(
    cbem: &CbemModel,
    core: &CoreModel,
    left: &Tensor,
    right: &Tensor,
    out: &CoreOutput,
    threshold: f32,
) -> Result<Tensor> {
    let rd = cbem
        .config()
        .lr_input
        .then(|| core.right_disparity(left, right))
        .transpose()?;
    let score = cbem.score(
        left,
        right,
        &out.disp.detach(),
        &out.sigma.detach(),
        rd.as_ref(),
    )?;
    Ok(score.detach().lt(threshold as f64)?.to_dtype(DType::F32)?)
}

/// The self-supervised loss of docs/DESIGN.md §5: the mean over the coarser stages of the masked mean of
/// smoothL1(d_final - d_i), with d_final a constant.
pub fn selfsup_loss(out: &CoreOutput, mask: &Tensor) -> Result<Tensor> {
    let n = out.stages.len();
    if n < 2 {
        return Err(Error::NeedsCascade {
            what: "fine-tuning",
        });
    }
    let target = out.disp.detach();
    let mut acc: Option<Tensor> = None;
    for st in &out.stages[..n - 1] {
        let t = loss::masked_mean(&loss::smooth_l1(&(&st.disp - &target)?)?, mask)?;
        acc = Some(match acc {
            None => t,
            Some(a) => (a + t)?,
        });
    }
    Ok((acc.expect("n >= 2") / (n - 1) as f64)?)
}

/// Mean validation self-supervised loss over whole (centre-cropped to 256) validation pairs, and
/// EPE statistics where they have ground truth (logged, never used for stopping).
pub fn validate(
    core: &CoreModel,
    cbem: &CbemModel,
    val: &[StereoSample],
    threshold: f32,
) -> Result<(f32, f32, Option<DispStats>)> {
    let dev = Device::Cpu;
    let dmax = core.config().dmax;
    let (mut sum, mut kept) = (0f32, 0f32);
    let mut stats: Option<DispStats> = None;
    for s in val {
        let s = center_crop(s, 256);
        let l = plane_tensor(&s.left, &dev)?;
        let r = plane_tensor(&s.right, &dev)?;
        let out = core.forward(&l, &r)?;
        let m = trust_mask(cbem, core, &l, &r, &out, threshold)?;
        sum += selfsup_loss(&out, &m)?.to_scalar::<f32>()?;
        kept += loss::mask_fraction(&m)?;
        if let Some(gt) = &s.disp {
            let pred = tensor_plane(&out.disp)?;
            stats
                .get_or_insert_with(DispStats::default)
                .accumulate(&pred.data, &gt.data, -dmax, dmax);
        }
    }
    let n = val.len().max(1) as f32;
    Ok((sum / n, kept / n, stats))
}
