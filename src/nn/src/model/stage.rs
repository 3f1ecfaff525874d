//! A refinement stage of the cascade: per-pixel hypotheses around the previous estimate, warped
//! right features, cost volume, aggregation and soft-argmin (docs/DESIGN.md §3).

use crate::config::RefineConfig;
use crate::model::aggregation::RefineAggregation;
use crate::model::features::StageFeatures;
use crate::ops;
use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;
use cbem_export::GraphBuilder;

/// A refinement stage: per-pixel range from the previous stage, float hypotheses, warped
/// features, cost volume, aggregation and soft-argmin.
#[derive(Debug, Clone)]
pub struct RefineStage {
    rc: RefineConfig,
    agg: RefineAggregation,
    s: Tensor,
    eps: Tensor,
    path: String,
    lim: f32,
}

impl RefineStage {
    /// Builds the stage at downsampling factor `scale`; weights under "agg{k}" and the range
    /// scalars under "range{k}.s" / "range{k}.eps" (k = stage number, 2 or 3), both initially 0.
    pub fn new(
        vb: VarBuilder,
        k: usize,
        scale: usize,
        rc: &RefineConfig,
        dmax: f32,
    ) -> Result<Self> {
        let cin = rc.groups + 2 * rc.concat_channels + 1;
        let agg = RefineAggregation::new(vb.pp(format!("agg{k}")), cin, rc)?;
        let rv = vb.pp(format!("range{k}"));
        let s = rv.get_with_hints(1, "s", candle_nn::Init::Const(0.0))?;
        let eps = rv.get_with_hints(1, "eps", candle_nn::Init::Const(0.0))?;
        Ok(RefineStage {
            rc: rc.clone(),
            agg,
            s,
            eps,
            path: rv.prefix(),
            lim: dmax / scale as f32,
        })
    }

    /// The cost volume [B, G + 2 cc + 1, D, H, W] for given hypotheses [B, D, H, W]: group
    /// correlation, left concat features, warped right concat features, hypothesis / lim.
    pub fn volume(&self, fl: &StageFeatures, fr: &StageFeatures, hyps: &Tensor) -> Result<Tensor> {
        let cg = self.rc.gwc_channels;
        let cc = self.rc.concat_channels;
        let right = Tensor::cat(&[&fr.0, &fr.1], 1)?;
        let wr = ops::warp_features(&right, hyps)?;
        let gc = ops::group_corr5(&fl.0.unsqueeze(2)?, &wr.narrow(1, 0, cg)?, self.rc.groups)?;
        let (b, dn, h, w) = hyps.dims4()?;
        let cl = fl.1.unsqueeze(2)?.broadcast_as((b, cc, dn, h, w))?;
        let hv = (hyps / self.lim as f64)?.unsqueeze(1)?;
        Tensor::cat(&[&gc, &cl, &wr.narrow(1, cg, cc)?, &hv], 1)
    }

    /// Previous estimate and uncertainty ([B, 1, h, w], previous-scale pixels) -> this stage's
    /// (d_hat, sigma) at twice the resolution in this stage's pixels.
    pub fn forward(
        &self,
        fl: &StageFeatures,
        fr: &StageFeatures,
        d_prev: &Tensor,
        sigma_prev: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let hyps = ops::refine_hypotheses(
            d_prev,
            sigma_prev,
            &self.s,
            &self.eps,
            self.rc.hypotheses,
            self.lim,
            self.rc.range_pool,
        )?;
        let v = self.volume(fl, fr, &hyps)?;
        let cost = self.agg.forward(&v)?;
        ops::soft_argmin_pixel(&cost, &hyps)
    }

    /// ONNX emission of [`RefineStage::forward`].
    pub fn emit(
        &self,
        g: &mut GraphBuilder,
        fl: &(String, String),
        fr: &(String, String),
        d_prev: &str,
        sigma_prev: &str,
    ) -> cbem_export::Result<(String, String)> {
        let s = g.weight_tensor(&format!("{}.s", self.path), &self.s)?;
        let eps = g.weight_tensor(&format!("{}.eps", self.path), &self.eps)?;
        let n = self.rc.hypotheses;
        let hyps = ops::emit_refine_hypotheses(
            g,
            d_prev,
            sigma_prev,
            &s,
            &eps,
            n,
            self.lim,
            self.rc.range_pool,
        );
        let cg = self.rc.gwc_channels;
        let cc = self.rc.concat_channels;
        // one set of taps for both right feature maps: no concat of the sources, no slices
        let taps = ops::emit_warp_taps(g, &fr.0, &hyps, n);
        let wg = ops::emit_warp_gather(g, &fr.0, &taps, cg);
        let wc = ops::emit_warp_gather(g, &fr.1, &taps, cc);
        let glu = g.unsqueeze(&fl.0, &[2]);
        let gc = ops::emit_group_corr5(g, &glu, &wg, cg, self.rc.groups);
        let clu = g.unsqueeze(&fl.1, &[2]);
        let over_d = g.const_i64(&[1, 1, n as i64, 1, 1]);
        let cl = g.node("Expand", &[&clu, &over_d], vec![]);
        let hv = g.mul_scalar(&hyps, 1.0 / self.lim);
        let hv = g.unsqueeze(&hv, &[1]);
        let v = g.concat(&[&gc, &cl, &wc, &hv], 1);
        let cost = self.agg.emit(g, &v, n)?;
        Ok(ops::emit_soft_argmin_pixel(g, &cost, &hyps))
    }
}
