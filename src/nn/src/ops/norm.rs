//! Activations and normalisations, among them the graph's input standardisation, whose formula
//! is part of the input contract (docs/DESIGN.md §2.4).

use candle_core::{Result, Tensor, D};
use cbem_core::contract::STD_EPS;
use cbem_export::GraphBuilder;

/// LeakyReLU with the model's slope.
pub fn leaky(x: &Tensor, alpha: f32) -> Result<Tensor> {
    x.maximum(&(x * alpha as f64)?)
}

/// Per-image standardisation over H and W of an [B, C, H, W] tensor: (x - mean) / (std + 1e-3).
/// Inside the network so that differing gains and offsets of the two views cancel.
pub fn standardize(x: &Tensor) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?.mean_keepdim(D::Minus2)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?.mean_keepdim(D::Minus2)?;
    xc.broadcast_div(&(var.sqrt()? + STD_EPS)?)
}

/// [`standardize`] with an optional override of the statistics: `Some((mean, std))` gives
/// (x - mean) / (std + 1e-3) with the caller's values instead of the image's own. A tiled
/// runner passes whole-scene statistics so that every tile is normalised alike.
pub fn standardize_with(x: &Tensor, stats: Option<(f32, f32)>) -> Result<Tensor> {
    let Some((mean, std)) = stats else {
        return standardize(x);
    };
    let one = |v: f32| {
        Tensor::new(&[v], x.device())?
            .to_dtype(x.dtype())?
            .reshape((1, 1, 1, 1))
    };
    // std + 1e-3 rounded in f32 as the graph's Add does it, for parity with onnxruntime.
    x.broadcast_sub(&one(mean)?)?
        .broadcast_div(&one(std + STD_EPS as f32)?)
}

/// ONNX emission of [`standardize`].
pub fn emit_standardize(g: &mut GraphBuilder, x: &str) -> String {
    let mean = g.reduce_mean(x, &[2, 3]);
    let xc = g.sub(x, &mean);
    let sq = g.mul(&xc, &xc);
    let var = g.reduce_mean(&sq, &[2, 3]);
    let sd = g.node("Sqrt", &[&var], vec![]);
    let sd = g.add_scalar(&sd, STD_EPS as f32);
    g.div(&xc, &sd)
}

/// ONNX emission of [`standardize_with`] driven by a graph value `stats` of shape [1, 3] holding
/// (mean, std, w): the statistics used are w * given + (1 - w) * the image's own, then
/// (x - mean_used) / (std_used + 1e-3).
///
/// The blend is written as w * a + (1 - w) * b rather than b + w * (a - b) because it is exact at
/// both ends: with w = 0 every intermediate equals [`emit_standardize`]'s (0 * a = 0, 1 * b = b,
/// 0 + b = b), so the default graph computes bit for bit what the stats-free graph did, and with
/// w = 1 the caller's values are used unrounded, as [`standardize_with`] does.
pub fn emit_standardize_with(g: &mut GraphBuilder, x: &str, stats: &str) -> String {
    let mean_img = g.reduce_mean(x, &[2, 3]);
    let d = g.sub(x, &mean_img);
    let sq = g.mul(&d, &d);
    let var = g.reduce_mean(&sq, &[2, 3]);
    let std_img = g.node("Sqrt", &[&var], vec![]);
    // [1, 3] -> [1, 3, 1, 1], then one [1, 1, 1, 1] value per statistic, broadcasting over N, C.
    let shape = g.const_i64(&[1, 3, 1, 1]);
    let st = g.node("Reshape", &[stats, &shape], vec![]);
    let mean = g.slice(&st, &[0], &[1], &[1]);
    let std = g.slice(&st, &[1], &[2], &[1]);
    let w = g.slice(&st, &[2], &[3], &[1]);
    let one = g.scalar_f32(1.0);
    let keep = g.sub(&one, &w);
    let blend = |g: &mut GraphBuilder, given: &str, own: &str| {
        let a = g.mul(&w, given);
        let b = g.mul(&keep, own);
        g.add(&a, &b)
    };
    let mean_used = blend(g, &mean, &mean_img);
    let std_used = blend(g, &std, &std_img);
    let xc = g.sub(x, &mean_used);
    let sd = g.add_scalar(&std_used, STD_EPS as f32);
    g.div(&xc, &sd)
}

/// Divides [B, C, H, W] features by their per-pixel L2 norm over channels (plus 1e-6).
pub fn l2_normalize(x: &Tensor) -> Result<Tensor> {
    let n = (x.sqr()?.sum_keepdim(1)? + 1e-12)?.sqrt()?;
    x.broadcast_div(&(n + 1e-6)?)
}

/// ONNX emission of [`l2_normalize`].
pub fn emit_l2_normalize(g: &mut GraphBuilder, x: &str) -> String {
    let sq = g.mul(x, x);
    let s = g.reduce_sum(&sq, &[1], true);
    let s = g.add_scalar(&s, 1e-12);
    let n = g.node("Sqrt", &[&s], vec![]);
    let n = g.add_scalar(&n, 1e-6);
    g.div(x, &n)
}
