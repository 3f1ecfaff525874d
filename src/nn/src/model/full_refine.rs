//! The optional full-resolution residual refinement after the last stage (docs/DESIGN.md §3).

use crate::layers::{
    act, conv2d, conv2d_zero, hourglass2d, Act, Conv2d, Emit, EmitResult, Hourglass2d,
};
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use cbem_export::GraphBuilder;

/// Weights that start at zero rather than Kaiming-normal (see [`FullRefine`]).
pub const ZERO_INIT: &[&str] = &["full.head.weight"];

/// Full-resolution refinement after the last stage: the cascade ends at 1/2 and its bilinear
/// upsampling cannot put a depth edge on the image edge, so a 2-D hourglass over the upsampled
/// disparity (divided by dmax) and the standardised left image adds a residual in pixels. Its head
/// starts at zero, so a core trained without it keeps its output when the refinement is added.
#[derive(Debug, Clone)]
pub struct FullRefine {
    stem: Act<Conv2d>,
    hg: Hourglass2d,
    head: Conv2d,
    dmax: f32,
}

impl FullRefine {
    /// Builds the refinement of width `c` under `vb` ("stem", "hg", "head").
    pub fn new(vb: VarBuilder, c: usize, dmax: f32) -> Result<Self> {
        Ok(FullRefine {
            stem: act(conv2d(vb.pp("stem"), 2, c, 3, 1)?),
            hg: hourglass2d(vb.pp("hg"), c)?,
            head: conv2d_zero(vb.pp("head"), c, 1, 3)?,
            dmax,
        })
    }

    /// Disparity [B, 1, H, W] in pixels and the standardised left view [B, 1, H, W] (H, W
    /// multiples of 4) -> the refined disparity.
    pub fn forward(&self, disp: &Tensor, left: &Tensor) -> Result<Tensor> {
        let x = Tensor::cat(&[&(disp / self.dmax as f64)?, left], 1)?;
        let h = self.hg.forward(&self.stem.forward(&x)?)?;
        disp + self.head.forward(&h)?
    }

    /// ONNX emission of [`FullRefine::forward`].
    pub fn emit(&self, g: &mut GraphBuilder, disp: &str, left: &str) -> EmitResult {
        let dn = g.mul_scalar(disp, 1.0 / self.dmax);
        let x = g.concat(&[&dn, left], 1);
        let t = self.stem.emit(g, &x)?;
        let t = self.hg.emit(g, &t)?;
        let r = self.head.emit(g, &t)?;
        Ok(g.add(disp, &r))
    }
}
