//! CBEM (docs/DESIGN.md §5): a small 2-D network that predicts, per pixel, whether the frozen core model's
//! disparity is wrong by more than 1 px, from the left-right reconstruction error E_LR and the
//! core's own uncertainty sigma. The network is trained
//! by `cbem-train` (step 2 of the routine) and exported as `cbem.onnx`.
//!
//! Inputs, both at full resolution, [B, 1, H, W]:
//! - E_LR = |W(Ir, d) - Il|: the right view warped by the core's left disparity with linear
//!   interpolation along x ([`ops::warp_features`] with one hypothesis; samples that fall outside
//!   the image count as 0, so there E_LR is the left intensity itself, a cue for pixels whose match
//!   left the view), minus the left view, on the [0, 1] intensities. There is one band, so the
//!   mean over channels of docs/DESIGN.md §5 is the identity.
//! - sigma / [`CbemConfig::sigma_scale`]: the core's sigma in pixels divided by a fixed scale
//!   (4 px) rather than by dmax, so that the input means the same thing for models of any range
//!   and is O(1) where it matters (sigma of 0.5 to a few px separates right from wrong).
//! - optionally ([`CbemConfig::lr_input`]) the left-right distance min(|d - d_r(x - d)|,
//!   [`LR_CAP_PX`]) / sigma_scale, d_r the core's disparity of the right view (the mirrored,
//!   swapped pair): the classical check, which ranks real-imagery errors as well as CBEM's
//!   photometric cue alone does and carries information E_LR lacks (docs/DESIGN.md §5).

use crate::error::{Error, Result};
use crate::layers::{self, act, Act, Conv2d, Emit, EmitResult};
use crate::ops;
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use cbem_core::contract::{CBEM_INPUTS, CBEM_OUTPUT, CBEM_RIGHT_INPUT, CBEM_SIZE_MULTIPLE};
use cbem_export::{Dim, GraphBuilder};
use serde::{Deserialize, Serialize};

/// H and W are padded to a multiple of this inside the network: the encoders halve the size and
/// each hourglass halves it twice more, and the way back up must land on the same sizes.
const SIZE_MULTIPLE: usize = CBEM_SIZE_MULTIPLE;

/// The left-right distance is capped here before it enters the network: beyond a few pixels a
/// disparity is wrong whatever the distance, and pixels whose match leaves the view (the warp
/// reads zeros there) would otherwise feed values of the size of the range.
pub const LR_CAP_PX: f32 = 16.0;

/// Architecture of CBEM.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CbemConfig {
    /// Preset this configuration came from.
    pub preset: String,
    /// Width of each input's encoder (full resolution, then 1/2).
    pub enc_channels: usize,
    /// Width of the hourglasses at 1/2 (2x at 1/4, 4x at 1/8).
    pub hg_channels: usize,
    /// Number of cascaded 2-D hourglasses (docs/DESIGN.md §5: two).
    pub hourglasses: usize,
    /// The core's sigma (pixels) is divided by this before it enters the network.
    pub sigma_scale: f32,
    /// A third input: the left-right distance of the core's disparity (the graph then takes the
    /// right view's disparity too). Off in the presets; absent in older configurations.
    #[serde(default)]
    pub lr_input: bool,
}

impl CbemConfig {
    /// Named presets: `tiny` (about 48 k weights; its 300 default steps at crops of 128 take
    /// about 30 s on 2 CPU cores) and `small` (about 190 k weights, roughly 3x slower per step).
    pub fn preset(name: &str) -> Result<Self> {
        let (enc, hg) = match name {
            "tiny" => (4, 8),
            "small" => (8, 16),
            _ => {
                return Err(Error::UnknownPreset {
                    family: "CBEM",
                    name: name.into(),
                    known: "tiny or small",
                })
            }
        };
        Ok(CbemConfig {
            preset: name.into(),
            enc_channels: enc,
            hg_channels: hg,
            hourglasses: 2,
            sigma_scale: 4.0,
            lr_input: false,
        })
    }
}

/// The CBEM network; weights under the VarBuilder paths "cbem.*".
#[derive(Debug, Clone)]
pub struct CbemModel {
    cfg: CbemConfig,
    enc_e: (Act<Conv2d>, Act<Conv2d>),
    enc_s: (Act<Conv2d>, Act<Conv2d>),
    enc_lr: Option<(Act<Conv2d>, Act<Conv2d>)>,
    fuse: Act<Conv2d>,
    hourglasses: Vec<layers::Hourglass2d>,
    head: Conv2d,
}

impl CbemModel {
    /// Builds the network under `vb.pp("cbem")`.
    pub fn new(vb: VarBuilder, cfg: &CbemConfig) -> candle_core::Result<Self> {
        let vb = vb.pp("cbem");
        let (c, h) = (cfg.enc_channels, cfg.hg_channels);
        // one encoder per input: conv 3x3 at full resolution, then stride 2 to 1/2
        let enc = |name: &str| -> candle_core::Result<(Act<Conv2d>, Act<Conv2d>)> {
            Ok((
                act(layers::conv2d(vb.pp(format!("{name}.conv0")), 1, c, 3, 1)?),
                act(layers::conv2d(vb.pp(format!("{name}.conv1")), c, c, 3, 2)?),
            ))
        };
        Ok(CbemModel {
            cfg: cfg.clone(),
            enc_e: enc("enc_elr")?,
            enc_s: enc("enc_sigma")?,
            enc_lr: cfg.lr_input.then(|| enc("enc_lr")).transpose()?,
            fuse: act(layers::conv2d(
                vb.pp("fuse"),
                (2 + usize::from(cfg.lr_input)) * c,
                h,
                3,
                1,
            )?),
            hourglasses: (0..cfg.hourglasses)
                .map(|i| layers::hourglass2d(vb.pp(format!("hg{i}")), h))
                .collect::<candle_core::Result<_>>()?,
            head: layers::conv2d(vb.pp("head"), h, 1, 1, 1)?,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &CbemConfig {
        &self.cfg
    }

    /// E_LR = |W(Ir, d) - Il| for [B, 1, H, W] views in [0, 1] and the left disparity (pixels).
    pub fn e_lr(left: &Tensor, right: &Tensor, disp: &Tensor) -> candle_core::Result<Tensor> {
        ops::warp_features(right, disp)?
            .squeeze(2)?
            .sub(left)?
            .abs()
    }

    /// The left-right distance min(|d - d_r(x - d)|, [`LR_CAP_PX`]) (pixels) of the left
    /// disparity `disp` against the right view's `right_disp` in the left's sign (x_l = x_r + d),
    /// both [B, 1, H, W]. d_r is sampled with the same linear warp as E_LR; where the match leaves
    /// the view it reads 0, so the distance is |d| there.
    pub fn lr_distance(disp: &Tensor, right_disp: &Tensor) -> candle_core::Result<Tensor> {
        ops::warp_features(right_disp, disp)?
            .squeeze(2)?
            .sub(disp)?
            .abs()?
            .clamp(0f32, LR_CAP_PX)
    }

    /// E_LR, the core's sigma (pixels) and, for a CBEM with [`CbemConfig::lr_input`], the
    /// left-right distance (pixels, [`CbemModel::lr_distance`]), all [B, 1, H, W] of any size ->
    /// the logit of "the core's disparity is off by more than 1 px", [B, 1, H, W].
    pub fn forward(
        &self,
        e_lr: &Tensor,
        sigma: &Tensor,
        lr: Option<&Tensor>,
    ) -> candle_core::Result<Tensor> {
        let (_, _, h, w) = e_lr.dims4()?;
        let e = ops::pad_to_multiple(e_lr, SIZE_MULTIPLE)?;
        let s = ops::pad_to_multiple(sigma, SIZE_MULTIPLE)?;
        let lr = lr
            .map(|t| ops::pad_to_multiple(t, SIZE_MULTIPLE))
            .transpose()?;
        let mut x = self.stem(&e, &s, lr.as_ref())?;
        for hg in &self.hourglasses {
            x = hg.forward(&x)?;
        }
        let logit = self.head.forward(&x)?;
        ops::upsample_bilinear(&logit, 2)?
            .narrow(2, 0, h)?
            .narrow(3, 0, w)
    }

    /// The encoders, their concatenation and the fusing conv: E_LR, sigma and the left-right
    /// distance (pixels; given exactly when the configuration has `lr_input`), all already padded
    /// to a multiple of 8 -> [B, hg_channels, H/2, W/2]. Public so that this part, which has only
    /// Conv, LeakyRelu, Mul and Concat, can be checked against candle-onnx too.
    pub fn stem(
        &self,
        e_lr: &Tensor,
        sigma: &Tensor,
        lr: Option<&Tensor>,
    ) -> candle_core::Result<Tensor> {
        let scale = (1.0 / self.cfg.sigma_scale) as f64;
        let enc = |e: &(Act<Conv2d>, Act<Conv2d>), x: &Tensor| e.1.forward(&e.0.forward(x)?);
        let mut parts = vec![
            enc(&self.enc_e, e_lr)?,
            enc(&self.enc_s, &(sigma * scale)?)?,
        ];
        match (&self.enc_lr, lr) {
            (Some(el), Some(t)) => parts.push(enc(el, &(t * scale)?)?),
            (None, None) => {}
            (have, _) => candle_core::bail!(
                "this CBEM {} the left-right distance",
                if have.is_some() { "needs" } else { "takes no" }
            ),
        }
        self.fuse.forward(&Tensor::cat(&parts, 1)?)
    }

    /// ONNX emission of [`CbemModel::stem`]; `lr` as there.
    pub fn emit_stem(
        &self,
        g: &mut GraphBuilder,
        e_lr: &str,
        sigma: &str,
        lr: Option<&str>,
    ) -> EmitResult {
        let scale = 1.0 / self.cfg.sigma_scale;
        let enc = |g: &mut GraphBuilder, e: &(Act<Conv2d>, Act<Conv2d>), x: &str| -> EmitResult {
            let t = e.0.emit(g, x)?;
            e.1.emit(g, &t)
        };
        let fe = enc(g, &self.enc_e, e_lr)?;
        let s = g.mul_scalar(sigma, scale);
        let mut parts = vec![fe, enc(g, &self.enc_s, &s)?];
        match (&self.enc_lr, lr) {
            (Some(el), Some(t)) => {
                let t = g.mul_scalar(t, scale);
                parts.push(enc(g, el, &t)?);
            }
            (None, None) => {}
            (have, _) => {
                return Err(cbem_export::Error::Graph(format!(
                    "this CBEM {} the left-right distance",
                    if have.is_some() { "needs" } else { "takes no" }
                )))
            }
        }
        let refs: Vec<&str> = parts.iter().map(String::as_str).collect();
        let cat = g.concat(&refs, 1);
        self.fuse.emit(g, &cat)
    }

    /// The score sigmoid(logit) from the views and the core's outputs (with the right view's
    /// disparity for a CBEM with `lr_input`): what `cbem.onnx` computes.
    pub fn score(
        &self,
        left: &Tensor,
        right: &Tensor,
        disp: &Tensor,
        sigma: &Tensor,
        right_disp: Option<&Tensor>,
    ) -> candle_core::Result<Tensor> {
        let e = Self::e_lr(left, right, disp)?;
        let lr = right_disp
            .map(|rd| Self::lr_distance(disp, rd))
            .transpose()?;
        candle_nn::ops::sigmoid(&self.forward(&e, sigma, lr.as_ref())?)
    }

    /// Emits E_LR from graph values `left`, `right`, `disparity` ([N, 1, H, W]).
    pub fn emit_e_lr(g: &mut GraphBuilder, left: &str, right: &str, disp: &str) -> String {
        let wr = ops::emit_warp_features(g, right, disp, 1, 1);
        let wr = g.squeeze(&wr, &[2]);
        let d = g.sub(&wr, left);
        g.node("Abs", &[&d], vec![])
    }

    /// Emits [`CbemModel::lr_distance`] from graph values `disp`, `right_disp` ([N, 1, H, W]).
    pub fn emit_lr_distance(g: &mut GraphBuilder, disp: &str, right_disp: &str) -> String {
        let wr = ops::emit_warp_features(g, right_disp, disp, 1, 1);
        let wr = g.squeeze(&wr, &[2]);
        let d = g.sub(&wr, disp);
        let a = g.node("Abs", &[&d], vec![]);
        let cap = g.scalar_f32(LR_CAP_PX);
        g.node("Min", &[&a, &cap], vec![])
    }

    /// Emits [`CbemModel::forward`] on graph values `e_lr`, `sigma` and `lr`; returns the logit.
    pub fn emit(
        &self,
        g: &mut GraphBuilder,
        e_lr: &str,
        sigma: &str,
        lr: Option<&str>,
    ) -> EmitResult {
        let e = ops::emit_pad_to_multiple(g, e_lr, SIZE_MULTIPLE);
        let s = ops::emit_pad_to_multiple(g, sigma, SIZE_MULTIPLE);
        let lr = lr.map(|t| ops::emit_pad_to_multiple(g, t, SIZE_MULTIPLE));
        let mut x = self.emit_stem(g, &e, &s, lr.as_deref())?;
        for hg in &self.hourglasses {
            x = hg.emit(g, &x)?;
        }
        let logit = self.head.emit(g, &x)?;
        let up = ops::emit_upsample_bilinear(g, &logit, 2);
        Ok(ops::emit_crop_like(g, &up, e_lr))
    }

    /// The CBEM graph: inputs `left`, `right` (the views as the core gets them, [0, 1]),
    /// `disparity`, `sigma` (the core graph's outputs), all f32 [N, 1, H, W] of any H and W;
    /// output `score` f32 [N, 1, H, W] in (0, 1), higher = more likely off by more than 1 px.
    ///
    /// A graph of its own rather than one combined with the core: a runner can compute the score
    /// on tiles of the core's (already stitched) output with its own tiling, and model folders
    /// without CBEM keep the unchanged `core.onnx` contract. E_LR is computed inside the graph
    /// (the same GatherElements linear warp as the cascade's feature warp), so the runner feeds
    /// only what it already has.
    pub fn to_onnx(&self) -> cbem_export::Result<cbem_export::candle_onnx::onnx::ModelProto> {
        let mut g = GraphBuilder::new("cbem-score");
        let dims: Vec<Dim> = vec!["N".into(), 1.into(), "H".into(), "W".into()];
        let names: Vec<String> = CBEM_INPUTS.iter().map(|n| g.input(n, &dims)).collect();
        let right_disp = self.cfg.lr_input.then(|| g.input(CBEM_RIGHT_INPUT, &dims));
        g.push_scope("e_lr");
        let e = Self::emit_e_lr(&mut g, &names[0], &names[1], &names[2]);
        let lr = right_disp.map(|rd| Self::emit_lr_distance(&mut g, &names[2], &rd));
        g.pop_scope();
        g.push_scope("cbem");
        let logit = self.emit(&mut g, &e, &names[3], lr.as_deref())?;
        let score = g.node("Sigmoid", &[&logit], vec![]);
        g.pop_scope();
        g.output(&score, CBEM_OUTPUT, &dims);
        Ok(g.finish(env!("CARGO_PKG_VERSION")))
    }
}

/// Builds CBEM and its variables.
pub fn build_cbem(cfg: &CbemConfig) -> Result<(VarMap, CbemModel)> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let m = CbemModel::new(vb, cfg)?;
    Ok((vm, m))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::{named_vars, seeded_init};

    #[test]
    fn forward_keeps_odd_sizes_and_names_weights_under_cbem() {
        let (vm, m) = build_cbem(&CbemConfig::preset("tiny").unwrap()).unwrap();
        seeded_init(&vm, 1).unwrap();
        let dev = Device::Cpu;
        let e = Tensor::rand(0f32, 1., (2, 1, 37, 53), &dev).unwrap();
        let s = Tensor::rand(0f32, 4., (2, 1, 37, 53), &dev).unwrap();
        let z = m.forward(&e, &s, None).unwrap();
        assert_eq!(z.dims(), &[2, 1, 37, 53]);
        // a CBEM without the left-right input refuses one, and one with it needs it
        assert!(m.forward(&e, &s, Some(&s)).is_err());
        let cfg = CbemConfig {
            lr_input: true,
            ..CbemConfig::preset("tiny").unwrap()
        };
        let (vm2, m2) = build_cbem(&cfg).unwrap();
        seeded_init(&vm2, 1).unwrap();
        assert!(m2.forward(&e, &s, None).is_err());
        assert_eq!(m2.forward(&e, &s, Some(&s)).unwrap().dims(), z.dims());
        let names: Vec<String> = named_vars(&vm).into_iter().map(|(k, _)| k).collect();
        assert!(names.iter().all(|n| n.starts_with("cbem.")), "{names:?}");
        assert!(
            names.iter().any(|n| n == "cbem.hg1.up6.weight"),
            "{names:?}"
        );
    }

    #[test]
    fn e_lr_is_zero_for_the_true_shift_inside_the_image() {
        let dev = Device::Cpu;
        let right: Vec<f32> = (0..20)
            .map(|i| (i as f32 * 0.3).sin() * 0.5 + 0.5)
            .collect();
        let left: Vec<f32> = (0..20)
            .map(|x| if x >= 3 { right[x - 3] } else { 0.3 })
            .collect();
        let l = Tensor::from_vec(left.clone(), (1, 1, 1, 20), &dev).unwrap();
        let r = Tensor::from_vec(right, (1, 1, 1, 20), &dev).unwrap();
        let d = Tensor::full(3f32, (1, 1, 1, 20), &dev).unwrap();
        let e: Vec<f32> = CbemModel::e_lr(&l, &r, &d)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(e[3..].iter().all(|v| v.abs() < 1e-6), "{e:?}");
        // outside the right view the warp reads zeros: E_LR is the left intensity
        assert!((e[0] - 0.3).abs() < 1e-6);
    }

    #[test]
    fn lr_distance_is_zero_where_both_views_agree_and_capped_elsewhere() {
        let dev = Device::Cpu;
        // left disparity 3 everywhere; the right view's disparity (left's sign) is 3 except at
        // right pixel 10, which left pixel 13 maps to, where it is 5
        let mut right = vec![3f32; 24];
        right[10] = 5.0;
        let d = Tensor::full(3f32, (1, 1, 1, 24), &dev).unwrap();
        let rd = Tensor::from_vec(right, (1, 1, 1, 24), &dev).unwrap();
        let lr: Vec<f32> = CbemModel::lr_distance(&d, &rd)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!((lr[13] - 2.0).abs() < 1e-6, "{lr:?}");
        assert!(lr[3..]
            .iter()
            .enumerate()
            .all(|(i, v)| i + 3 == 13 || v.abs() < 1e-6));
        // a disparity far outside the view's match reads 0 and is capped
        let far = Tensor::full(40f32, (1, 1, 1, 24), &dev).unwrap();
        let lr: Vec<f32> = CbemModel::lr_distance(&far, &rd)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(lr.iter().all(|&v| v == LR_CAP_PX), "{lr:?}");
    }
}
