//! The core stereo model: shared multi-scale features, a concatenation + group-wise correlation
//! cost volume over the signed disparity range, 3-D aggregation and soft-argmin with uncertainty.

use crate::config::{ModelConfig, RefineConfig};
use crate::nn::{
    self, act, conv2d, conv2d_zero, hourglass2d, Act, Conv2d, Conv3d, Emit, EmitResult, Hourglass2d,
};
use crate::ops;
use candle_core::{Device, Module, Result, Tensor};
use candle_nn::VarBuilder;
use cbem_export::{Attr, Dim, GraphBuilder};

/// Names of the core graph's optional standardisation inputs ([1, 3] = mean, std, w) for the
/// left and the right view; see [`CoreModel::to_onnx`].
pub use cbem_core::contract::STATS_INPUTS;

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
            let down = act(nn::conv2d(vb.pp(format!("enc{i}.down")), cin, co, 3, 2)?);
            let conv = act(nn::conv2d(vb.pp(format!("enc{i}.conv")), co, co, 3, 1)?);
            enc.push((down, conv));
            cin = co;
        }
        let up16 = act(nn::conv2d(vb.pp("up16"), c[3], c[2], 3, 1)?);
        let fuse8 = act(nn::conv2d(vb.pp("fuse8"), 2 * c[2], c[2], 3, 1)?);
        let gwc = nn::conv2d(vb.pp("gwc"), c[2], c[2], 3, 1)?;
        let concat = nn::conv2d(vb.pp("concat"), c[2], cfg.concat_channels, 1, 1)?;
        // decoder levels of the refinement stages: 1/4 (skip of enc1), then 1/2 (skip of enc0)
        let mut dec = Vec::new();
        let mut cin = c[2];
        for (i, r) in cfg.refine.iter().enumerate() {
            let f = ModelConfig::STAGE1_SCALE >> (i + 1);
            let co = c[1 - i];
            dec.push(DecoderLevel {
                up: act(nn::conv2d(vb.pp(format!("up{}", 2 * f)), cin, co, 3, 1)?),
                fuse: act(nn::conv2d(vb.pp(format!("fuse{f}")), 2 * co, co, 3, 1)?),
                gwc: nn::conv2d(vb.pp(format!("gwc{f}")), co, r.gwc_channels, 3, 1)?,
                concat: nn::conv2d(vb.pp(format!("concat{f}")), co, r.concat_channels, 1, 1)?,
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
        let u = self.up16.forward(&nn::upsample2(&skips[3])?)?;
        let mut f = self.fuse8.forward(&Tensor::cat(&[&u, &skips[2]], 1)?)?;
        let mut out = vec![(
            ops::l2_normalize(&self.gwc.forward(&f)?)?,
            self.concat.forward(&f)?,
        )];
        for (i, lv) in self.dec.iter().enumerate() {
            let u = lv.up.forward(&nn::upsample2(&f)?)?;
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
        let up = nn::emit_upsample2(g, &skips[3]);
        let u = self.up16.emit(g, &up)?;
        let cat = g.concat(&[&u, &skips[2]], 1);
        let mut f = self.fuse8.emit(g, &cat)?;
        let gw = self.gwc.emit(g, &f)?;
        let gn = ops::emit_l2_normalize(g, &gw);
        let cc = self.concat.emit(g, &f)?;
        let mut out = vec![(gn, cc)];
        for (i, lv) in self.dec.iter().enumerate() {
            let up = nn::emit_upsample2(g, &f);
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

/// Aggregation of a refinement stage: conv3d + residual block, hourglasses, head.
#[derive(Debug, Clone)]
pub struct RefineAggregation {
    stem: Act<Conv3d>,
    res: (Act<Conv3d>, Conv3d),
    hourglasses: Vec<nn::Hourglass3d>,
    head: (Act<Conv3d>, Conv3d),
    alpha: f32,
}

impl RefineAggregation {
    /// Builds the aggregation under `vb` ("agg2", "agg3").
    pub fn new(vb: VarBuilder, cin: usize, rc: &RefineConfig) -> Result<Self> {
        let a = rc.agg_channels;
        Ok(RefineAggregation {
            stem: act(nn::conv3d(vb.pp("stem0"), cin, a, 3)?),
            res: (
                act(nn::conv3d(vb.pp("res0.a"), a, a, 3)?),
                nn::conv3d(vb.pp("res0.b"), a, a, 3)?,
            ),
            hourglasses: (0..rc.hourglasses)
                .map(|i| nn::hourglass3d(vb.pp(format!("hg{i}")), a))
                .collect::<Result<_>>()?,
            head: (
                act(nn::conv3d(vb.pp("head0"), a, a, 3)?),
                nn::conv3d(vb.pp("head1"), a, 1, 3)?,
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
        let hyps = ops::emit_refine_hypotheses(g, d_prev, sigma_prev, &s, &eps, n, self.lim);
        let cg = self.rc.gwc_channels;
        let cc = self.rc.concat_channels;
        let right = g.concat(&[&fr.0, &fr.1], 1);
        let wr = ops::emit_warp_features(g, &right, &hyps, cg + cc, n);
        let wg = g.slice(&wr, &[0], &[cg as i64], &[1]);
        let wc = g.slice(&wr, &[cg as i64], &[(cg + cc) as i64], &[1]);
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

/// One stage's output, brought to input resolution.
#[derive(Debug, Clone)]
pub struct StageOutput {
    /// Downsampling factor the stage works at (8, 4, 2).
    pub scale: usize,
    /// Its disparity upsampled to input resolution, pixels, [B, 1, H, W].
    pub disp: Tensor,
    /// Its uncertainty, upsampled likewise, pixels, [B, 1, H, W].
    pub sigma: Tensor,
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
    /// Every stage's output, coarse to fine; the last one is `disp` / `sigma`.
    pub stages: Vec<StageOutput>,
}

/// The core model: stage 1 at 1/8 over the whole signed range, then (with `stages = 3`) the
/// refinement stages at 1/4 and 1/2.
#[derive(Debug, Clone)]
pub struct CoreModel {
    cfg: ModelConfig,
    feat: FeatureNet,
    agg: Aggregation,
    refine: Vec<RefineStage>,
    full: Option<FullRefine>,
}

impl CoreModel {
    /// Builds the model; weights live under the VarBuilder paths "feat.*" and "agg1.*".
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        cfg.validate()
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let feat = FeatureNet::new(vb.pp("feat"), cfg)?;
        let vol_ch = cfg.groups + 2 * cfg.concat_channels;
        let agg = Aggregation::new(vb.pp("agg1"), vol_ch, cfg)?;
        let scales = cfg.stage_scales();
        let refine = cfg
            .refine
            .iter()
            .enumerate()
            .map(|(i, rc)| RefineStage::new(vb.clone(), i + 2, scales[i + 1], rc, cfg.dmax))
            .collect::<Result<_>>()?;
        let full = match cfg.full_refine {
            Some(c) => Some(FullRefine::new(vb.pp("full"), c, cfg.dmax)?),
            None => None,
        };
        Ok(CoreModel {
            cfg: cfg.clone(),
            feat,
            agg,
            refine,
            full,
        })
    }

    /// The refinement stages (empty for a single-stage model).
    pub fn refine_stages(&self) -> &[RefineStage] {
        &self.refine
    }

    /// The model's configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    fn hypotheses(&self, dev: &Device) -> Result<Tensor> {
        let h: Vec<f32> = self.cfg.stage1_shifts().iter().map(|&s| s as f32).collect();
        Tensor::new(h.as_slice(), dev)
    }

    /// Runs the model on intensity images [B, 1, H, W] in [0, 1] of any size, each view
    /// standardised by its own mean and std.
    pub fn forward(&self, left: &Tensor, right: &Tensor) -> Result<CoreOutput> {
        self.forward_with_stats(left, right, None, None)
    }

    /// [`CoreModel::forward`] with optional (mean, std) per view replacing the image's own in the
    /// input standardisation: the candle counterpart of the graph inputs `left_stats` and
    /// `right_stats` set to (mean, std, 1). Tiled inference passes whole-scene values so that a
    /// tile is normalised as the whole scene would be.
    pub fn forward_with_stats(
        &self,
        left: &Tensor,
        right: &Tensor,
        left_stats: Option<(f32, f32)>,
        right_stats: Option<(f32, f32)>,
    ) -> Result<CoreOutput> {
        let (_, _, h, w) = left.dims4()?;
        let m = ModelConfig::SIZE_MULTIPLE;
        let l = ops::pad_to_multiple(&ops::standardize_with(left, left_stats)?, m)?;
        let r = ops::pad_to_multiple(&ops::standardize_with(right, right_stats)?, m)?;
        let fl = self.feat.forward_levels(&l)?;
        let fr = self.feat.forward_levels(&r)?;
        let (cl, fl0) = (&fl[0].1, &fl[0].0);
        let (cr, fr0) = (&fr[0].1, &fr[0].0);
        let mut slices = Vec::new();
        for s in self.cfg.stage1_shifts() {
            let gc = ops::group_corr(fl0, &ops::shift_x(fr0, s)?, self.cfg.groups)?;
            slices.push(Tensor::cat(&[&gc, cl, &ops::shift_x(cr, s)?], 1)?);
        }
        let volume = Tensor::stack(&slices, 2)?;
        let cost = self.agg.forward(&volume)?;
        let (mut d, mut sigma) = ops::soft_argmin(&cost, &self.hypotheses(left.device())?)?;
        let f = ModelConfig::STAGE1_SCALE;
        let disp_coarse = (&d * f as f64)?;
        let full = |d: &Tensor, sigma: &Tensor, f: usize| -> Result<StageOutput> {
            let disp = ops::upsample_bilinear(&(d * f as f64)?, f)?
                .narrow(2, 0, h)?
                .narrow(3, 0, w)?;
            let sigma = (ops::upsample_bilinear(sigma, f)? * f as f64)?
                .narrow(2, 0, h)?
                .narrow(3, 0, w)?;
            Ok(StageOutput {
                scale: f,
                disp,
                sigma,
            })
        };
        let mut stages = vec![full(&d, &sigma, f)?];
        for (i, st) in self.refine.iter().enumerate() {
            (d, sigma) = st.forward(&fl[i + 1], &fr[i + 1], &d, &sigma)?;
            stages.push(full(&d, &sigma, f >> (i + 1))?);
        }
        if let Some(fr) = &self.full {
            let f = f >> self.refine.len();
            let up = ops::upsample_bilinear(&(&d * f as f64)?, f)?;
            let disp = fr.forward(&up, &l)?.narrow(2, 0, h)?.narrow(3, 0, w)?;
            let sigma = stages.last().expect("at least stage 1").sigma.clone();
            stages.push(StageOutput {
                scale: 1,
                disp,
                sigma,
            });
        }
        let last = stages.last().expect("at least stage 1").clone();
        Ok(CoreOutput {
            disp: last.disp,
            sigma: last.sigma,
            disp_coarse,
            stages,
        })
    }

    /// Emits the whole model as one ONNX graph with inputs `left`, `right` ([N, 1, H, W], any H
    /// and W) and outputs `disparity`, `sigma` ([N, 1, H, W]).
    ///
    /// Two optional inputs `left_stats`, `right_stats` ([1, 3] = mean, std, w) override the
    /// standardisation statistics of each view (see [`ops::emit_standardize_with`]). They are
    /// also initializers holding (0, 1, 0), the default when a caller does not feed them, which
    /// keeps the per-image behaviour and the two-input contract of older runners.
    pub fn to_onnx(&self) -> cbem_export::Result<cbem_export::candle_onnx::onnx::ModelProto> {
        let mut g = GraphBuilder::new("cbem-core");
        let dims: Vec<Dim> = vec!["N".into(), 1.into(), "H".into(), "W".into()];
        let [left_name, right_name] = cbem_core::contract::CORE_INPUTS;
        let left = g.input(left_name, &dims);
        let right = g.input(right_name, &dims);
        let no_stats = Tensor::new(&[[0f32, 1., 0.]], &Device::Cpu)?;
        let stats_dims: Vec<Dim> = vec![1.into(), 3.into()];
        let left_stats = g.input_with_default(STATS_INPUTS[0], &stats_dims, &no_stats)?;
        let right_stats = g.input_with_default(STATS_INPUTS[1], &stats_dims, &no_stats)?;
        let m = ModelConfig::SIZE_MULTIPLE;
        g.push_scope("prep");
        let sl = ops::emit_standardize_with(&mut g, &left, &left_stats);
        let l = ops::emit_pad_to_multiple(&mut g, &sl, m);
        let sr = ops::emit_standardize_with(&mut g, &right, &right_stats);
        let r = ops::emit_pad_to_multiple(&mut g, &sr, m);
        g.pop_scope();
        g.push_scope("feat");
        let fls = self.feat.emit_levels(&mut g, &l)?;
        let frs = self.feat.emit_levels(&mut g, &r)?;
        let (fl, cl) = fls[0].clone();
        let (fr, cr) = frs[0].clone();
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
        let (mut d, mut sigma) = ops::emit_soft_argmin(&mut g, &cost, &hyps);
        g.pop_scope();
        let mut f = ModelConfig::STAGE1_SCALE;
        for (i, st) in self.refine.iter().enumerate() {
            g.push_scope(&format!("stage{}", i + 2));
            (d, sigma) = st.emit(&mut g, &fls[i + 1], &frs[i + 1], &d, &sigma)?;
            g.pop_scope();
            f /= 2;
        }
        g.push_scope("head");
        let dc = g.mul_scalar(&d, f as f32);
        let mut du = ops::emit_upsample_bilinear(&mut g, &dc, f);
        g.pop_scope();
        if let Some(fr) = &self.full {
            g.push_scope("full");
            du = fr.emit(&mut g, &du, &l)?;
            g.pop_scope();
        }
        g.push_scope("head");
        let disp = ops::emit_crop_like(&mut g, &du, &left);
        let su = ops::emit_upsample_bilinear(&mut g, &sigma, f);
        let su = g.mul_scalar(&su, f as f32);
        let sig = ops::emit_crop_like(&mut g, &su, &left);
        g.pop_scope();
        let [disp_name, sigma_name] = cbem_core::contract::CORE_OUTPUTS;
        g.output(&disp, disp_name, &dims);
        g.output(&sig, sigma_name, &dims);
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

    #[test]
    fn cascade_keeps_input_size_and_returns_every_stage() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let cfg = ModelConfig::preset("tiny3").unwrap();
        let m = CoreModel::new(vb, &cfg).unwrap();
        let l = Tensor::rand(0f32, 1., (2, 1, 45, 70), &dev).unwrap();
        let r = Tensor::rand(0f32, 1., (2, 1, 45, 70), &dev).unwrap();
        let o = m.forward(&l, &r).unwrap();
        assert_eq!(o.stages.len(), 3);
        for (st, f) in o.stages.iter().zip([8, 4, 2]) {
            assert_eq!(st.scale, f);
            assert_eq!(st.disp.dims(), &[2, 1, 45, 70]);
            assert_eq!(st.sigma.dims(), &[2, 1, 45, 70]);
        }
        let d: Vec<f32> = o.disp.flatten_all().unwrap().to_vec1().unwrap();
        assert!(d
            .iter()
            .all(|v| v.is_finite() && *v >= -cfg.dmax && *v <= cfg.dmax));
        let names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        for n in [
            "range2.s",
            "range3.eps",
            "agg3.hg0.up6.weight",
            "feat.gwc2.weight",
        ] {
            assert!(names.iter().any(|x| x == n), "{n} missing: {names:?}");
        }
    }

    #[test]
    fn full_refinement_starts_as_the_identity() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let mut cfg = ModelConfig::preset("tiny3").unwrap();
        cfg.full_refine = Some(4);
        let m = CoreModel::new(vb, &cfg).unwrap();
        crate::init::seeded_init(&vm, 3).unwrap();
        let l = Tensor::rand(0f32, 1., (1, 1, 40, 52), &dev).unwrap();
        let r = Tensor::rand(0f32, 1., (1, 1, 40, 52), &dev).unwrap();
        let o = m.forward(&l, &r).unwrap();
        assert_eq!(o.stages.len(), 4);
        assert_eq!(o.stages[3].scale, 1);
        let diff = (&o.disp - &o.stages[2].disp)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(diff, 0.0);
        let names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        for n in [
            "full.stem.weight",
            "full.hg.down1.weight",
            "full.head.weight",
        ] {
            assert!(names.iter().any(|x| x == n), "{n} missing: {names:?}");
        }
        assert!(ZERO_INIT.iter().all(|z| names.iter().any(|n| n == z)));
    }

    #[test]
    fn single_stage_presets_have_no_refinement_weights() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let cfg = ModelConfig::preset("tiny").unwrap();
        let _m = CoreModel::new(vb, &cfg).unwrap();
        let names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        assert!(
            names.iter().all(|n| n.starts_with("feat.enc")
                || n.starts_with("agg1.")
                || ["feat.up16", "feat.fuse8", "feat.gwc.", "feat.concat."]
                    .iter()
                    .any(|p| n.starts_with(p))),
            "{names:?}"
        );
    }
}
