//! The cascaded core model: its candle forward and its whole ONNX graph, both built from the
//! same stages.

use crate::config::ModelConfig;
use crate::model::aggregation::Aggregation;
use crate::model::features::FeatureNet;
use crate::model::full_refine::FullRefine;
use crate::model::stage::RefineStage;
use crate::ops;
use candle_core::{Device, Result, Tensor};
use candle_nn::VarBuilder;
use cbem_core::contract::STATS_INPUTS;
use cbem_export::{Attr, Dim, GraphBuilder};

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

    /// The right view's final disparity in the left view's sign (x_l = x_r + d), detached: the
    /// model run on the mirrored, swapped pair and flipped back (docs/DESIGN.md §2.1), which is
    /// what a CBEM with the left-right input and the runner's left-right check compare against.
    pub fn right_disparity(&self, left: &Tensor, right: &Tensor) -> Result<Tensor> {
        let back = self.forward(&ops::flip_x(right)?, &ops::flip_x(left)?)?;
        ops::flip_x(&back.disp.detach().contiguous()?)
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
        let io = emit_inputs(&mut g)?;
        g.push_scope("feat");
        let fls = self.feat.emit_levels(&mut g, &io.l)?;
        let frs = self.feat.emit_levels(&mut g, &io.r)?;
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
        self.emit_head(&mut g, &io, &d, &sigma, f)?;
        Ok(g.finish(env!("CARGO_PKG_VERSION")))
    }

    /// The scale (input pixels per stage pixel) of the stage whose output feeds the last
    /// refinement stage; None for a single-stage model.
    fn last_seed_scale(&self) -> Option<usize> {
        (!self.refine.is_empty()).then(|| ModelConfig::STAGE1_SCALE >> (self.refine.len() - 1))
    }

    /// The last refinement stage alone, seeded by `seed_disp` / `seed_sigma` ([B, 1, H, W] at
    /// the input's resolution, input pixels) instead of the earlier stages (docs/DESIGN.md §8):
    /// the seed is padded like the views, averaged over blocks of the previous stage's scale and
    /// divided by it, so that the stage gets the resolution and units its predecessor would
    /// hand it. The two-scale run feeds it the base run's answer, upsampled, for its 2x pass.
    /// Returns (disparity, sigma) at input size as [`CoreModel::forward`] does.
    pub fn forward_last_seeded(
        &self,
        left: &Tensor,
        right: &Tensor,
        stats: [Option<(f32, f32)>; 2],
        seed_disp: &Tensor,
        seed_sigma: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let (Some(fp), Some(last)) = (self.last_seed_scale(), self.refine.last()) else {
            candle_core::bail!("a seeded last stage needs a model with refinement stages")
        };
        let (_, _, h, w) = left.dims4()?;
        let m = ModelConfig::SIZE_MULTIPLE;
        let l = ops::pad_to_multiple(&ops::standardize_with(left, stats[0])?, m)?;
        let r = ops::pad_to_multiple(&ops::standardize_with(right, stats[1])?, m)?;
        let k = self.refine.len();
        let fl = self.feat.forward_levels(&l)?;
        let fr = self.feat.forward_levels(&r)?;
        let native = |t: &Tensor| -> Result<Tensor> {
            ops::pad_to_multiple(t, m)?.avg_pool2d((fp, fp))? * (1.0 / fp as f64)
        };
        let (d, sigma) = last.forward(&fl[k], &fr[k], &native(seed_disp)?, &native(seed_sigma)?)?;
        let f = fp / 2;
        let mut disp = ops::upsample_bilinear(&(&d * f as f64)?, f)?;
        if let Some(full) = &self.full {
            disp = full.forward(&disp, &l)?;
        }
        let sigma = (ops::upsample_bilinear(&sigma, f)? * f as f64)?;
        Ok((
            disp.narrow(2, 0, h)?.narrow(3, 0, w)?,
            sigma.narrow(2, 0, h)?.narrow(3, 0, w)?,
        ))
    }

    /// ONNX emission of [`CoreModel::forward_last_seeded`]: the core graph's inputs plus
    /// `seed_disparity` and `seed_sigma` ([N, 1, H, W]), its outputs. None for a single-stage
    /// model, which has no last refinement stage to seed.
    pub fn to_onnx_last(
        &self,
    ) -> cbem_export::Result<Option<cbem_export::candle_onnx::onnx::ModelProto>> {
        let (Some(fp), Some(last)) = (self.last_seed_scale(), self.refine.last()) else {
            return Ok(None);
        };
        let mut g = GraphBuilder::new("cbem-core-last");
        let io = emit_inputs(&mut g)?;
        let [seed_d, seed_s] = cbem_core::contract::SEED_INPUTS;
        let seed_d = g.input(seed_d, &io.dims);
        let seed_s = g.input(seed_s, &io.dims);
        let k = self.refine.len();
        g.push_scope("feat");
        let fls = self.feat.emit_levels(&mut g, &io.l)?;
        let frs = self.feat.emit_levels(&mut g, &io.r)?;
        g.pop_scope();
        g.push_scope("seed");
        let mut native = |x: &str| {
            let p = ops::emit_pad_to_multiple(&mut g, x, ModelConfig::SIZE_MULTIPLE);
            let k = vec![fp as i64; 2];
            let a = vec![
                Attr::Ints("kernel_shape", k.clone()),
                Attr::Ints("strides", k),
            ];
            let pooled = g.node("AveragePool", &[&p], a);
            g.mul_scalar(&pooled, 1.0 / fp as f32)
        };
        let (d0, s0) = (native(&seed_d), native(&seed_s));
        g.pop_scope();
        g.push_scope(&format!("stage{}", k + 1));
        let (d, sigma) = last.emit(&mut g, &fls[k], &frs[k], &d0, &s0)?;
        g.pop_scope();
        self.emit_head(&mut g, &io, &d, &sigma, fp / 2)?;
        Ok(Some(g.finish(env!("CARGO_PKG_VERSION"))))
    }

    /// The graph's tail: the last stage's (d, sigma) at 1/`f` brought to the input's size (and
    /// through the full-resolution refinement when the model has one), as the outputs.
    fn emit_head(
        &self,
        g: &mut GraphBuilder,
        io: &GraphInputs,
        d: &str,
        sigma: &str,
        f: usize,
    ) -> cbem_export::Result<()> {
        g.push_scope("head");
        let dc = g.mul_scalar(d, f as f32);
        let mut du = ops::emit_upsample_bilinear(g, &dc, f);
        g.pop_scope();
        if let Some(fr) = &self.full {
            g.push_scope("full");
            du = fr.emit(g, &du, &io.l)?;
            g.pop_scope();
        }
        g.push_scope("head");
        let disp = ops::emit_crop_like(g, &du, &io.left);
        let su = ops::emit_upsample_bilinear(g, sigma, f);
        let su = g.mul_scalar(&su, f as f32);
        let sig = ops::emit_crop_like(g, &su, &io.left);
        g.pop_scope();
        let [disp_name, sigma_name] = cbem_core::contract::CORE_OUTPUTS;
        g.output(&disp, disp_name, &io.dims);
        g.output(&sig, sigma_name, &io.dims);
        Ok(())
    }
}

/// The views as a core graph takes them: the raw inputs and the standardised, padded planes.
struct GraphInputs {
    dims: Vec<Dim>,
    left: String,
    l: String,
    r: String,
}

/// The core graphs' common inputs (`left`, `right` and the optional statistics, see
/// [`CoreModel::to_onnx`]) and their standardisation and padding.
fn emit_inputs(g: &mut GraphBuilder) -> cbem_export::Result<GraphInputs> {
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
    let sl = ops::emit_standardize_with(g, &left, &left_stats);
    let l = ops::emit_pad_to_multiple(g, &sl, m);
    let sr = ops::emit_standardize_with(g, &right, &right_stats);
    let r = ops::emit_pad_to_multiple(g, &sr, m);
    g.pop_scope();
    Ok(GraphInputs { dims, left, l, r })
}
