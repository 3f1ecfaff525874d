//! CBEM's loss: BCE against [|gt - d| > 1 px] on valid pixels, with a clamped positive-class
//! weight per batch (docs/DESIGN.md §5).

use crate::error::Result;
use candle_core::Tensor;
use cbem_core::metrics::gt_valid;

/// Per-pixel BCE weights of a batch: (a, b) with loss = sum(a softplus(-z) + b softplus(z)) /
/// valid pixels; a = pos_weight on wrong valid pixels, b = 1 on right valid pixels, both 0 on
/// invalid ground truth. Returns (a, b, valid count, pos_weight, positives).
fn bce_weights(
    disp: &[f32],
    gt: &[f32],
    dmax: f32,
    max_pw: f32,
) -> (Vec<f32>, Vec<f32>, usize, f32, usize) {
    let mut pos = vec![0f32; gt.len()];
    let mut neg = vec![0f32; gt.len()];
    let (mut np, mut nn) = (0usize, 0usize);
    for i in 0..gt.len() {
        if !gt_valid(gt[i], -dmax, dmax) {
            continue;
        }
        if (gt[i] - disp[i]).abs() > 1.0 || !disp[i].is_finite() {
            pos[i] = 1.0;
            np += 1;
        } else {
            neg[i] = 1.0;
            nn += 1;
        }
    }
    let pw = if np == 0 || nn == 0 {
        1.0
    } else {
        (nn as f32 / np as f32).clamp(1.0 / max_pw, max_pw)
    };
    for p in &mut pos {
        *p *= pw;
    }
    (pos, neg, np + nn, pw, np)
}

/// log(1 + e^z), stable for large |z|.
fn softplus(z: &Tensor) -> candle_core::Result<Tensor> {
    z.relu()? + (z.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// The weighted BCE of logits `z` against the labels of a batch (see [`CbemTrainConfig`]).
/// Returns (loss, pos_weight, fraction of wrong pixels).
pub fn bce_loss(
    z: &Tensor,
    disp: &[f32],
    gt: &[f32],
    dmax: f32,
    max_pw: f32,
) -> Result<(Tensor, f32, f32)> {
    let (a, b, n, pw, np) = bce_weights(disp, gt, dmax, max_pw);
    let shape = z.shape().clone();
    let a = Tensor::from_vec(a, &shape, z.device())?;
    let b = Tensor::from_vec(b, &shape, z.device())?;
    let sum = ((a * softplus(&z.neg()?)?)? + (b * softplus(z)?)?)?.sum_all()?;
    let loss = (sum / n.max(1) as f64)?;
    Ok((loss, pw, np as f32 / n.max(1) as f32))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn bce_weights_balance_the_classes_and_skip_invalid_pixels() {
        let disp = [0.0f32; 6];
        let gt = [0.0, 0.5, 3.0, -999.0, 0.2, 0.1];
        let (a, b, n, pw, np) = bce_weights(&disp, &gt, 32.0, 20.0);
        assert_eq!((n, np), (5, 1));
        assert_eq!(pw, 4.0);
        assert_eq!(a, vec![0., 0., 4., 0., 0., 0.]);
        assert_eq!(b, vec![1., 1., 0., 0., 1., 1.]);
        // clamped, and 1 when a class is missing
        let gt2 = [0.0, 0.0, 0.0, 0.0, 0.0, 9.0];
        assert_eq!(bce_weights(&disp, &gt2, 32.0, 2.0).3, 2.0);
        assert_eq!(bce_weights(&disp, &[0.0; 6], 32.0, 20.0).3, 1.0);
    }

    #[test]
    fn bce_loss_matches_the_closed_form() {
        let dev = Device::Cpu;
        let z = Tensor::new(&[[[[2.0f32, -1.0, 30.0, -40.0]]]], &dev).unwrap();
        let disp = [0.0f32; 4];
        let gt = [5.0, 0.0, 0.0, 5.0]; // wrong, right, right, wrong
        let (l, pw, frac) = bce_loss(&z, &disp, &gt, 32.0, 20.0).unwrap();
        assert_eq!((pw, frac), (1.0, 0.5));
        let sp = |x: f64| (1.0 + x.exp()).ln();
        let want = (sp(-2.0) + sp(-1.0) + 30.0 + 40.0) / 4.0;
        let got = l.to_scalar::<f32>().unwrap() as f64;
        assert!((got - want).abs() < 1e-4, "{got} vs {want}");
    }
}
