//! CBEM's error-score quality on a labelled set, next to the core's raw sigma.

use crate::batch::plane_tensor;
use crate::cbem_training::data::prepare;
use crate::error::Result;
use candle_core::Device;
use cbem_core::dataset::StereoSample;
use cbem_nn::cbem::CbemModel;
use cbem_nn::model::CoreModel;
use serde::Serialize;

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
    let data = prepare(core, samples, cbem.config().lr_input)?;
    let dev = Device::Cpu;
    let (mut score, mut sigma, mut pred, mut gt) = (vec![], vec![], vec![], vec![]);
    for p in &data {
        let e = plane_tensor(&p.e_lr, &dev)?;
        let s = plane_tensor(&p.sigma, &dev)?;
        let lr = p.lr.as_ref().map(|q| plane_tensor(q, &dev)).transpose()?;
        let z = cbem.forward(&e, &s, lr.as_ref())?;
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
