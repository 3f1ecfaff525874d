//! Disparity regression: soft-argmin over hypotheses and the uncertainty sigma
//! (docs/DESIGN.md §3).

use candle_core::{Result, Tensor};
use cbem_export::{Attr, GraphBuilder};

/// Soft-argmin over hypotheses: p = softmax(-cost) along dim 1; returns (d_hat, sigma) with
/// sigma = sqrt(sum (d - d_hat)^2 p), both [B, 1, H, W]. `hyps` is [D] in coarse pixels.
pub fn soft_argmin(cost: &Tensor, hyps: &Tensor) -> Result<(Tensor, Tensor)> {
    let dn = hyps.dim(0)?;
    let p = candle_nn::ops::softmax(&cost.neg()?, 1)?;
    let hv = hyps.reshape((1, dn, 1, 1))?;
    let d = p.broadcast_mul(&hv)?.sum_keepdim(1)?;
    let var = p
        .broadcast_mul(&hv.broadcast_sub(&d)?.sqr()?)?
        .sum_keepdim(1)?;
    let sigma = (var + 1e-6)?.sqrt()?;
    Ok((d, sigma))
}

/// ONNX emission of [`soft_argmin`]; `hyps` values are baked in as a constant.
pub fn emit_soft_argmin(g: &mut GraphBuilder, cost: &str, hyps: &[f32]) -> (String, String) {
    let neg = g.node("Neg", &[cost], vec![]);
    let p = g.node("Softmax", &[&neg], vec![Attr::Int("axis", 1)]);
    let hv = g.const_f32(&[1, hyps.len() as i64, 1, 1], hyps);
    let pd = g.mul(&p, &hv);
    let d = g.reduce_sum(&pd, &[1], true);
    let diff = g.sub(&hv, &d);
    let sq = g.mul(&diff, &diff);
    let psq = g.mul(&p, &sq);
    let var = g.reduce_sum(&psq, &[1], true);
    let var = g.add_scalar(&var, 1e-6);
    let sigma = g.node("Sqrt", &[&var], vec![]);
    (d, sigma)
}

/// Soft-argmin over per-pixel hypotheses `hyps` [B, D, H, W]: like [`soft_argmin`], returns
/// (d_hat, sigma) [B, 1, H, W] in the hypotheses' units.
pub fn soft_argmin_pixel(cost: &Tensor, hyps: &Tensor) -> Result<(Tensor, Tensor)> {
    let p = candle_nn::ops::softmax(&cost.neg()?, 1)?;
    let d = (&p * hyps)?.sum_keepdim(1)?;
    let var = (&p * hyps.broadcast_sub(&d)?.sqr()?)?.sum_keepdim(1)?;
    let sigma = (var + 1e-6)?.sqrt()?;
    Ok((d, sigma))
}

/// ONNX emission of [`soft_argmin_pixel`].
pub fn emit_soft_argmin_pixel(g: &mut GraphBuilder, cost: &str, hyps: &str) -> (String, String) {
    let neg = g.node("Neg", &[cost], vec![]);
    let p = g.node("Softmax", &[&neg], vec![Attr::Int("axis", 1)]);
    let pd = g.mul(&p, hyps);
    let d = g.reduce_sum(&pd, &[1], true);
    let diff = g.sub(hyps, &d);
    let sq = g.mul(&diff, &diff);
    let psq = g.mul(&p, &sq);
    let var = g.reduce_sum(&psq, &[1], true);
    let var = g.add_scalar(&var, 1e-6);
    let sigma = g.node("Sqrt", &[&var], vec![]);
    (d, sigma)
}
