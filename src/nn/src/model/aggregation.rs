//! 3-D cost aggregation: stage 1's over the whole signed range, and the refinement stages' own
//! (docs/DESIGN.md §3).

use crate::config::{ModelConfig, RefineConfig};
use crate::layers::{self, act, Act, Conv3d, Emit, EmitResult};
use crate::ops;
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use cbem_export::{Attr, GraphBuilder};

/// 3-D aggregation of the cost volume into one cost per hypothesis.
#[derive(Debug, Clone)]
pub struct Aggregation {
    stem: Vec<Act<Conv3d>>,
    blocks: Vec<(Act<Conv3d>, Conv3d)>,
    head: (Act<Conv3d>, Conv3d),
    alpha: f32,
}

impl Aggregation {
    /// Builds the aggregation under `vb` ("agg1").
    pub fn new(vb: VarBuilder, cin: usize, cfg: &ModelConfig) -> Result<Self> {
        let a = cfg.agg_channels;
        let stem = vec![
            act(layers::conv3d(vb.pp("stem0"), cin, a, 3)?),
            act(layers::conv3d(vb.pp("stem1"), a, a, 3)?),
        ];
        let blocks = (0..cfg.agg_blocks)
            .map(|i| {
                Ok((
                    act(layers::conv3d(vb.pp(format!("res{i}.a")), a, a, 3)?),
                    layers::conv3d(vb.pp(format!("res{i}.b")), a, a, 3)?,
                ))
            })
            .collect::<Result<_>>()?;
        let head = (
            act(layers::conv3d(vb.pp("head0"), a, a, 3)?),
            layers::conv3d(vb.pp("head1"), a, 1, 3)?,
        );
        Ok(Aggregation {
            stem,
            blocks,
            head,
            alpha: ModelConfig::LEAKY,
        })
    }

    /// Volume [B, C, D, H, W] -> cost [B, D, H, W].
    pub fn forward(&self, v: &Tensor) -> Result<Tensor> {
        let mut h = v.clone();
        for s in &self.stem {
            h = s.forward(&h)?;
        }
        for (a, b) in &self.blocks {
            let r = b.forward(&a.forward(&h)?)?;
            h = ops::leaky(&(h + r)?, self.alpha)?;
        }
        let c = self.head.1.forward(&self.head.0.forward(&h)?)?;
        c.squeeze(1)
    }

    /// ONNX emission of [`Aggregation::forward`].
    pub fn emit(&self, g: &mut GraphBuilder, v: &str) -> EmitResult {
        let mut h = v.to_string();
        for s in &self.stem {
            h = s.emit(g, &h)?;
        }
        for (a, b) in &self.blocks {
            let t = a.emit(g, &h)?;
            let r = b.emit(g, &t)?;
            let sum = g.add(&h, &r);
            h = g.leaky_relu(&sum, self.alpha);
        }
        let t = self.head.0.emit(g, &h)?;
        let c = self.head.1.emit(g, &t)?;
        Ok(g.squeeze(&c, &[1]))
    }
}

/// Aggregation of a refinement stage: conv3d + residual block, hourglasses, head.
#[derive(Debug, Clone)]
pub struct RefineAggregation {
    stem: Act<Conv3d>,
    res: (Act<Conv3d>, Conv3d),
    hourglasses: Vec<layers::Hourglass3d>,
    head: (Act<Conv3d>, Conv3d),
    alpha: f32,
}

impl RefineAggregation {
    /// Builds the aggregation under `vb` ("agg2", "agg3").
    pub fn new(vb: VarBuilder, cin: usize, rc: &RefineConfig) -> Result<Self> {
        let a = rc.agg_channels;
        Ok(RefineAggregation {
            stem: act(layers::conv3d(vb.pp("stem0"), cin, a, 3)?),
            res: (
                act(layers::conv3d(vb.pp("res0.a"), a, a, 3)?),
                layers::conv3d(vb.pp("res0.b"), a, a, 3)?,
            ),
            hourglasses: (0..rc.hourglasses)
                .map(|i| layers::hourglass3d(vb.pp(format!("hg{i}")), a))
                .collect::<Result<_>>()?,
            head: (
                act(layers::conv3d(vb.pp("head0"), a, a, 3)?),
                layers::conv3d(vb.pp("head1"), a, 1, 3)?,
            ),
            alpha: ModelConfig::LEAKY,
        })
    }

    /// Zero planes appended to D so the hourglasses halve it twice; H and W already are
    /// multiples of 4 (the input is padded to 32, the finest stage is at 1/2).
    fn d_pad(d: usize) -> usize {
        (4 - d % 4) % 4
    }

    /// Volume [B, C, D, H, W] -> cost [B, D, H, W].
    pub fn forward(&self, v: &Tensor) -> Result<Tensor> {
        let d = v.dim(2)?;
        let h0 = self.stem.forward(v)?;
        let r = self.res.1.forward(&self.res.0.forward(&h0)?)?;
        let mut h = ops::leaky(&(h0 + r)?, self.alpha)?;
        let pd = Self::d_pad(d);
        if !self.hourglasses.is_empty() && pd > 0 {
            h = h.pad_with_zeros(2, 0, pd)?;
        }
        for hg in &self.hourglasses {
            h = hg.forward(&h)?;
        }
        if !self.hourglasses.is_empty() && pd > 0 {
            h = h.narrow(2, 0, d)?;
        }
        let c = self.head.1.forward(&self.head.0.forward(&h)?)?;
        c.squeeze(1)
    }

    /// ONNX emission of [`RefineAggregation::forward`]; `d` is the static number of hypotheses.
    pub fn emit(&self, g: &mut GraphBuilder, v: &str, d: usize) -> EmitResult {
        let h0 = self.stem.emit(g, v)?;
        let t = self.res.0.emit(g, &h0)?;
        let r = self.res.1.emit(g, &t)?;
        let sum = g.add(&h0, &r);
        let mut h = g.leaky_relu(&sum, self.alpha);
        let pd = Self::d_pad(d) as i64;
        let padded = !self.hourglasses.is_empty() && pd > 0;
        if padded {
            let p = g.const_i64(&[0, 0, 0, 0, 0, 0, 0, pd, 0, 0]);
            h = g.node("Pad", &[&h, &p], vec![Attr::Str("mode", "constant".into())]);
        }
        for hg in &self.hourglasses {
            h = hg.emit(g, &h)?;
        }
        if padded {
            h = g.slice(&h, &[0], &[d as i64], &[2]);
        }
        let t = self.head.0.emit(g, &h)?;
        let c = self.head.1.emit(g, &t)?;
        Ok(g.squeeze(&c, &[1]))
    }
}
