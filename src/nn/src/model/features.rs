//! The shared feature extractor (a small UNet) and the features of one view at one stage.

use crate::config::ModelConfig;
use crate::layers::{self, act, Act, Conv2d, Emit};
use crate::ops;
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use cbem_export::GraphBuilder;

/// Shared feature extractor (a small UNet): encoder to 1/16, decoder back to 1/8, and for the
/// cascade on to 1/4 and 1/2, with group-correlation and concatenation heads at each stage's
/// resolution.
#[derive(Debug, Clone)]
pub struct FeatureNet {
    enc: Vec<(Act<Conv2d>, Act<Conv2d>)>,
    up16: Act<Conv2d>,
    fuse8: Act<Conv2d>,
    gwc: Conv2d,
    concat: Conv2d,
    dec: Vec<DecoderLevel>,
}

/// One extra decoder level of the cascade: nearest x2 up + conv, concat skip, conv, heads.
#[derive(Debug, Clone)]
struct DecoderLevel {
    up: Act<Conv2d>,
    fuse: Act<Conv2d>,
    gwc: Conv2d,
    concat: Conv2d,
}

/// Features of one view at one stage's resolution: (unit-norm correlation features,
/// concatenation features).
pub type StageFeatures = (Tensor, Tensor);

impl FeatureNet {
    /// Builds the extractor under `vb` ("feat").
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        let c = cfg.feat_channels;
        let mut enc = Vec::new();
        let mut cin = 1;
        for (i, &co) in c.iter().enumerate() {
            let down = act(layers::conv2d(
                vb.pp(format!("enc{i}.down")),
                cin,
                co,
                3,
                2,
            )?);
            let conv = act(layers::conv2d(vb.pp(format!("enc{i}.conv")), co, co, 3, 1)?);
            enc.push((down, conv));
            cin = co;
        }
        let up16 = act(layers::conv2d(vb.pp("up16"), c[3], c[2], 3, 1)?);
        let fuse8 = act(layers::conv2d(vb.pp("fuse8"), 2 * c[2], c[2], 3, 1)?);
        let gwc = layers::conv2d(vb.pp("gwc"), c[2], c[2], 3, 1)?;
        let concat = layers::conv2d(vb.pp("concat"), c[2], cfg.concat_channels, 1, 1)?;
        // decoder levels of the refinement stages: 1/4 (skip of enc1), then 1/2 (skip of enc0)
        let mut dec = Vec::new();
        let mut cin = c[2];
        for (i, r) in cfg.refine.iter().enumerate() {
            let f = ModelConfig::STAGE1_SCALE >> (i + 1);
            let co = c[1 - i];
            dec.push(DecoderLevel {
                up: act(layers::conv2d(
                    vb.pp(format!("up{}", 2 * f)),
                    cin,
                    co,
                    3,
                    1,
                )?),
                fuse: act(layers::conv2d(vb.pp(format!("fuse{f}")), 2 * co, co, 3, 1)?),
                gwc: layers::conv2d(vb.pp(format!("gwc{f}")), co, r.gwc_channels, 3, 1)?,
                concat: layers::conv2d(vb.pp(format!("concat{f}")), co, r.concat_channels, 1, 1)?,
            });
            cin = co;
        }
        Ok(FeatureNet {
            enc,
            up16,
            fuse8,
            gwc,
            concat,
            dec,
        })
    }

    /// Features of every stage, coarse to fine: stage 1 at 1/8 (linear, unit-norm correlation features, so
    /// that correlation measures similarity rather than brightness from the first step on), then
    /// one pair per decoder level (1/4, 1/2).
    pub fn forward_levels(&self, x: &Tensor) -> Result<Vec<StageFeatures>> {
        let mut skips = Vec::new();
        let mut h = x.clone();
        for (down, conv) in &self.enc {
            h = conv.forward(&down.forward(&h)?)?;
            skips.push(h.clone());
        }
        let u = self.up16.forward(&layers::upsample2(&skips[3])?)?;
        let mut f = self.fuse8.forward(&Tensor::cat(&[&u, &skips[2]], 1)?)?;
        let mut out = vec![(
            ops::l2_normalize(&self.gwc.forward(&f)?)?,
            self.concat.forward(&f)?,
        )];
        for (i, lv) in self.dec.iter().enumerate() {
            let u = lv.up.forward(&layers::upsample2(&f)?)?;
            f = lv.fuse.forward(&Tensor::cat(&[&u, &skips[1 - i]], 1)?)?;
            out.push((
                ops::l2_normalize(&lv.gwc.forward(&f)?)?,
                lv.concat.forward(&f)?,
            ));
        }
        Ok(out)
    }

    /// ONNX emission of [`FeatureNet::forward_levels`].
    pub fn emit_levels(
        &self,
        g: &mut GraphBuilder,
        x: &str,
    ) -> cbem_export::Result<Vec<(String, String)>> {
        let mut skips = Vec::new();
        let mut h = x.to_string();
        for (down, conv) in &self.enc {
            let d = down.emit(g, &h)?;
            h = conv.emit(g, &d)?;
            skips.push(h.clone());
        }
        let up = layers::emit_upsample2(g, &skips[3]);
        let u = self.up16.emit(g, &up)?;
        let cat = g.concat(&[&u, &skips[2]], 1);
        let mut f = self.fuse8.emit(g, &cat)?;
        let gw = self.gwc.emit(g, &f)?;
        let gn = ops::emit_l2_normalize(g, &gw);
        let cc = self.concat.emit(g, &f)?;
        let mut out = vec![(gn, cc)];
        for (i, lv) in self.dec.iter().enumerate() {
            let up = layers::emit_upsample2(g, &f);
            let u = lv.up.emit(g, &up)?;
            let cat = g.concat(&[&u, &skips[1 - i]], 1);
            f = lv.fuse.emit(g, &cat)?;
            let gw = lv.gwc.emit(g, &f)?;
            let gn = ops::emit_l2_normalize(g, &gw);
            let cc = lv.concat.emit(g, &f)?;
            out.push((gn, cc));
        }
        Ok(out)
    }
}
