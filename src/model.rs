//! The core stereo model: shared multi-scale features, a concatenation + group-wise correlation
//! cost volume over the signed disparity range, 3-D aggregation and soft-argmin with uncertainty.

use crate::config::ModelConfig;
use crate::nn::{self, act, Act, Conv2d, Conv3d, Emit, EmitResult};
use crate::ops;
use candle_core::{Device, Module, Result, Tensor};
use candle_nn::VarBuilder;
use cbem_export::{Dim, GraphBuilder};

/// Shared feature extractor (a small UNet): encoder to 1/16, decoder back to 1/8.
#[derive(Debug, Clone)]
pub struct FeatureNet {
    enc: Vec<(Act<Conv2d>, Act<Conv2d>)>,
    up16: Act<Conv2d>,
    fuse8: Act<Conv2d>,
    gwc: Conv2d,
    concat: Conv2d,
}

impl FeatureNet {
    /// Builds the extractor under `vb` ("feat").
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        let c = cfg.feat_channels;
        let mut enc = Vec::new();
        let mut cin = 1;
        for (i, &co) in c.iter().enumerate() {
            let down = act(nn::conv2d(vb.pp(format!("enc{i}.down")), cin, co, 3, 2)?);
            let conv = act(nn::conv2d(vb.pp(format!("enc{i}.conv")), co, co, 3, 1)?);
            enc.push((down, conv));
            cin = co;
        }
        let up16 = act(nn::conv2d(vb.pp("up16"), c[3], c[2], 3, 1)?);
        let fuse8 = act(nn::conv2d(vb.pp("fuse8"), 2 * c[2], c[2], 3, 1)?);
        let gwc = nn::conv2d(vb.pp("gwc"), c[2], c[2], 3, 1)?;
        let concat = nn::conv2d(vb.pp("concat"), c[2], cfg.concat_channels, 1, 1)?;
        Ok(FeatureNet {
            enc,
            up16,
            fuse8,
            gwc,
            concat,
        })
    }

    /// Standardised image [B, 1, H, W] -> (group-correlation features, concatenation features)
    /// at 1/8. The correlation features are linear and unit-norm per pixel, so that correlation
    /// measures similarity rather than brightness from the first step on.
    pub fn forward(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let mut skips = Vec::new();
        let mut h = x.clone();
        for (down, conv) in &self.enc {
            h = conv.forward(&down.forward(&h)?)?;
            skips.push(h.clone());
        }
        let u = self.up16.forward(&nn::upsample2(&skips[3])?)?;
        let f8 = self.fuse8.forward(&Tensor::cat(&[&u, &skips[2]], 1)?)?;
        let g = ops::l2_normalize(&self.gwc.forward(&f8)?)?;
        let cc = self.concat.forward(&f8)?;
        Ok((g, cc))
    }

    /// ONNX emission of [`FeatureNet::forward`].
    pub fn emit(&self, g: &mut GraphBuilder, x: &str) -> cbem_export::Result<(String, String)> {
        let mut skips = Vec::new();
        let mut h = x.to_string();
        for (down, conv) in &self.enc {
            let d = down.emit(g, &h)?;
            h = conv.emit(g, &d)?;
            skips.push(h.clone());
        }
        let up = nn::emit_upsample2(g, &skips[3]);
        let u = self.up16.emit(g, &up)?;
        let cat = g.concat(&[&u, &skips[2]], 1);
        let f8 = self.fuse8.emit(g, &cat)?;
        let gw = self.gwc.emit(g, &f8)?;
        let gn = ops::emit_l2_normalize(g, &gw);
        let cc = self.concat.emit(g, &f8)?;
        Ok((gn, cc))
    }
}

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
            act(nn::conv3d(vb.pp("stem0"), cin, a, 3)?),
            act(nn::conv3d(vb.pp("stem1"), a, a, 3)?),
        ];
        let blocks = (0..cfg.agg_blocks)
            .map(|i| {
                Ok((
                    act(nn::conv3d(vb.pp(format!("res{i}.a")), a, a, 3)?),
                    nn::conv3d(vb.pp(format!("res{i}.b")), a, a, 3)?,
                ))
            })
            .collect::<Result<_>>()?;
        let head = (
            act(nn::conv3d(vb.pp("head0"), a, a, 3)?),
            nn::conv3d(vb.pp("head1"), a, 1, 3)?,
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

/// What the core model returns for a batch of pairs.
#[derive(Debug, Clone)]
pub struct CoreOutput {
    /// Left disparity at input resolution, pixels, [B, 1, H, W].
    pub disp: Tensor,
    /// Its uncertainty (standard deviation of the hypothesis distribution), pixels, [B, 1, H, W].
    pub sigma: Tensor,
    /// Stage-1 disparity at 1/8, in full-resolution pixels, [B, 1, H/8, W/8] (of the padded size).
    pub disp_coarse: Tensor,
}

/// The core model (stage 1 of the cascade).
#[derive(Debug, Clone)]
pub struct CoreModel {
    cfg: ModelConfig,
    feat: FeatureNet,
    agg: Aggregation,
}

impl CoreModel {
    /// Builds the model; weights live under the VarBuilder paths "feat.*" and "agg1.*".
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        cfg.validate()
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let feat = FeatureNet::new(vb.pp("feat"), cfg)?;
        let vol_ch = cfg.groups + 2 * cfg.concat_channels;
        let agg = Aggregation::new(vb.pp("agg1"), vol_ch, cfg)?;
        Ok(CoreModel {
            cfg: cfg.clone(),
            feat,
            agg,
        })
    }

    /// The model's configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    fn hypotheses(&self, dev: &Device) -> Result<Tensor> {
        let h: Vec<f32> = self.cfg.stage1_shifts().iter().map(|&s| s as f32).collect();
        Tensor::new(h.as_slice(), dev)
    }

    /// Runs the model on intensity images [B, 1, H, W] in [0, 1] of any size.
    pub fn forward(&self, left: &Tensor, right: &Tensor) -> Result<CoreOutput> {
        let (_, _, h, w) = left.dims4()?;
        let m = ModelConfig::SIZE_MULTIPLE;
        let l = ops::pad_to_multiple(&ops::standardize(left)?, m)?;
        let r = ops::pad_to_multiple(&ops::standardize(right)?, m)?;
        let (fl, cl) = self.feat.forward(&l)?;
        let (fr, cr) = self.feat.forward(&r)?;
        let mut slices = Vec::new();
        for s in self.cfg.stage1_shifts() {
            let gc = ops::group_corr(&fl, &ops::shift_x(&fr, s)?, self.cfg.groups)?;
            slices.push(Tensor::cat(&[&gc, &cl, &ops::shift_x(&cr, s)?], 1)?);
        }
        let volume = Tensor::stack(&slices, 2)?;
        let cost = self.agg.forward(&volume)?;
        let (d, sigma) = ops::soft_argmin(&cost, &self.hypotheses(left.device())?)?;
        let f = ModelConfig::STAGE1_SCALE;
        let disp_coarse = (d * f as f64)?;
        let disp = ops::upsample_bilinear(&disp_coarse, f)?
            .narrow(2, 0, h)?
            .narrow(3, 0, w)?;
        let sigma = (ops::upsample_bilinear(&sigma, f)? * f as f64)?
            .narrow(2, 0, h)?
            .narrow(3, 0, w)?;
        Ok(CoreOutput {
            disp,
            sigma,
            disp_coarse,
        })
    }

    /// Emits the whole model as one ONNX graph with inputs `left`, `right` ([N, 1, H, W], any H
    /// and W) and outputs `disparity`, `sigma` ([N, 1, H, W]).
    pub fn to_onnx(&self) -> cbem_export::Result<cbem_export::candle_onnx::onnx::ModelProto> {
        let mut g = GraphBuilder::new("cbem-core");
        let dims: Vec<Dim> = vec!["N".into(), 1.into(), "H".into(), "W".into()];
        let left = g.input("left", &dims);
        let right = g.input("right", &dims);
        let m = ModelConfig::SIZE_MULTIPLE;
        g.push_scope("prep");
        let sl = ops::emit_standardize(&mut g, &left);
        let l = ops::emit_pad_to_multiple(&mut g, &sl, m);
        let sr = ops::emit_standardize(&mut g, &right);
        let r = ops::emit_pad_to_multiple(&mut g, &sr, m);
        g.pop_scope();
        g.push_scope("feat");
        let (fl, cl) = self.feat.emit(&mut g, &l)?;
        let (fr, cr) = self.feat.emit(&mut g, &r)?;
        g.pop_scope();
        g.push_scope("volume");
        let mut slices = Vec::new();
        for s in self.cfg.stage1_shifts() {
            let frs = ops::emit_shift_x(&mut g, &fr, s);
            let gc = ops::emit_group_corr(
                &mut g,
                &fl,
                &frs,
                self.cfg.feat_channels[2],
                self.cfg.groups,
            );
            let crs = ops::emit_shift_x(&mut g, &cr, s);
            let cat = g.concat(&[&gc, &cl, &crs], 1);
            slices.push(g.unsqueeze(&cat, &[2]));
        }
        let refs: Vec<&str> = slices.iter().map(String::as_str).collect();
        let volume = g.concat(&refs, 2);
        g.pop_scope();
        g.push_scope("agg1");
        let cost = self.agg.emit(&mut g, &volume)?;
        g.pop_scope();
        g.push_scope("head");
        let hyps: Vec<f32> = self.cfg.stage1_shifts().iter().map(|&s| s as f32).collect();
        let (d, sigma) = ops::emit_soft_argmin(&mut g, &cost, &hyps);
        let f = ModelConfig::STAGE1_SCALE;
        let dc = g.mul_scalar(&d, f as f32);
        let du = ops::emit_upsample_bilinear(&mut g, &dc, f);
        let disp = ops::emit_crop_like(&mut g, &du, &left);
        let su = ops::emit_upsample_bilinear(&mut g, &sigma, f);
        let su = g.mul_scalar(&su, f as f32);
        let sig = ops::emit_crop_like(&mut g, &su, &left);
        g.pop_scope();
        g.output(&disp, "disparity", &dims);
        g.output(&sig, "sigma", &dims);
        Ok(g.finish(env!("CARGO_PKG_VERSION")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use candle_nn::VarMap;

    #[test]
    fn forward_keeps_input_size_for_odd_sizes() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let cfg = ModelConfig::preset("tiny").unwrap();
        let m = CoreModel::new(vb, &cfg).unwrap();
        let l = Tensor::rand(0f32, 1., (1, 1, 45, 70), &dev).unwrap();
        let r = Tensor::rand(0f32, 1., (1, 1, 45, 70), &dev).unwrap();
        let o = m.forward(&l, &r).unwrap();
        assert_eq!(o.disp.dims(), &[1, 1, 45, 70]);
        assert_eq!(o.sigma.dims(), &[1, 1, 45, 70]);
        let d: Vec<f32> = o.disp.flatten_all().unwrap().to_vec1().unwrap();
        assert!(d
            .iter()
            .all(|v| v.is_finite() && *v >= -cfg.dmax && *v <= cfg.dmax));
        // every variable is named by its path
        let names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        assert!(
            names.iter().any(|n| n == "feat.enc0.down.weight"),
            "{names:?}"
        );
    }
}
