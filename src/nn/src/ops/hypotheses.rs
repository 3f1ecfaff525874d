//! The per-pixel hypotheses of a refinement stage from the previous estimate and its sigma
//! (docs/DESIGN.md §3).

use crate::ops::resize::emit_upsample_bilinear;
use crate::ops::resize::upsample_bilinear;
use candle_core::{Result, Tensor};
use cbem_export::{Attr, GraphBuilder};

/// Hypotheses of a refinement stage (docs/DESIGN.md §3). From the previous stage's estimate `d` and
/// uncertainty `sigma` ([B, 1, h, w], previous-scale pixels) and the learnable scalars `s`,
/// `eps` ([1]): the range d ± ((s + 1) sigma + eps) is upsampled x2 bilinearly (values x2), widened
/// symmetrically to at least `n - 1` px (one pixel between hypotheses), shifted inside
/// [-lim, lim] where it pokes out and then clamped there (shifting first keeps its width, unlike
/// an independent clamp of both ends, CFNet issue 23). With `pool` = p > 0 the range's ends are
/// first spread to the minimum / maximum over each pixel's (2p + 1)^2 neighbourhood, so that a
/// pixel next to a small tall object also searches the object's disparity (docs/DESIGN.md §3).
/// Returns `n` float hypotheses lo + k (hi - lo) / (n - 1), k = 0..n-1, [B, n, 2h, 2w].
pub fn refine_hypotheses(
    d: &Tensor,
    sigma: &Tensor,
    s: &Tensor,
    eps: &Tensor,
    n: usize,
    lim: f32,
    pool: usize,
) -> Result<Tensor> {
    let half = sigma
        .broadcast_mul(&(s + 1.0)?.reshape((1, 1, 1, 1))?)?
        .broadcast_add(&eps.reshape((1, 1, 1, 1))?)?;
    let lo = spread(&(d - &half)?, pool, false)?;
    let hi = spread(&(d + &half)?, pool, true)?;
    let lo = (upsample_bilinear(&lo, 2)? * 2.0)?;
    let hi = (upsample_bilinear(&hi, 2)? * 2.0)?;
    let c = ((&lo + &hi)? * 0.5)?;
    let hw = ((hi - &lo)? * 0.5)?.maximum((n - 1) as f32 * 0.5)?;
    let lo = (&c - &hw)?;
    let hi = (&c + &hw)?;
    let lim = lim as f64;
    let shift = ((lo.affine(-1.0, -lim)?).relu()? - (hi.affine(1.0, -lim)?).relu()?)?;
    let lo = (lo + &shift)?.clamp(-lim, lim)?;
    let hi = (hi + &shift)?.clamp(-lim, lim)?;
    let ks: Vec<f32> = (0..n).map(|k| k as f32 / (n - 1) as f32).collect();
    let ks = Tensor::from_vec(ks, (1, n, 1, 1), d.device())?.to_dtype(d.dtype())?;
    lo.broadcast_add(&(hi - &lo)?.broadcast_mul(&ks)?)
}

/// The maximum (`max`) or minimum of `x` [B, 1, h, w] over each pixel's (2 pool + 1)^2
/// neighbourhood, edges replicated; `x` itself when `pool` is 0. Separable maxima of shifted
/// views rather than a max-pool, whose backward candle has only for non-overlapping windows.
fn spread(x: &Tensor, pool: usize, max: bool) -> Result<Tensor> {
    if pool == 0 {
        return Ok(x.clone());
    }
    let mut v = if max { x.clone() } else { x.neg()? };
    for dim in [2, 3] {
        let n = v.dim(dim)?;
        let p = v.pad_with_same(dim, pool, pool)?;
        let mut m = p.narrow(dim, 0, n)?;
        for k in 1..=2 * pool {
            m = m.maximum(&p.narrow(dim, k, n)?)?;
        }
        v = m;
    }
    if max {
        Ok(v)
    } else {
        v.neg()
    }
}

/// ONNX emission of [`spread`]: a stride-1 MaxPool, whose implicit padding never wins a maximum
/// and so gives the same values as replicated edges.
fn emit_spread(g: &mut GraphBuilder, x: &str, pool: usize, max: bool) -> String {
    if pool == 0 {
        return x.to_string();
    }
    let k = (2 * pool + 1) as i64;
    let p = pool as i64;
    let v = if max {
        x.to_string()
    } else {
        g.node("Neg", &[x], vec![])
    };
    let v = g.node(
        "MaxPool",
        &[&v],
        vec![
            Attr::Ints("kernel_shape", vec![k, k]),
            Attr::Ints("pads", vec![p, p, p, p]),
            Attr::Ints("strides", vec![1, 1]),
        ],
    );
    if max {
        v
    } else {
        g.node("Neg", &[&v], vec![])
    }
}

/// ONNX emission of [`refine_hypotheses`]; `s` and `eps` are the names of [1] initializers.
#[allow(clippy::too_many_arguments)] // the candle function's arguments plus the graph
pub fn emit_refine_hypotheses(
    g: &mut GraphBuilder,
    d: &str,
    sigma: &str,
    s: &str,
    eps: &str,
    n: usize,
    lim: f32,
    pool: usize,
) -> String {
    let s1 = g.add_scalar(s, 1.0);
    let half = g.mul(sigma, &s1);
    let half = g.add(&half, eps);
    let lo = g.sub(d, &half);
    let hi = g.add(d, &half);
    let lo = emit_spread(g, &lo, pool, false);
    let hi = emit_spread(g, &hi, pool, true);
    let lo = emit_upsample_bilinear(g, &lo, 2);
    let lo = g.mul_scalar(&lo, 2.0);
    let hi = emit_upsample_bilinear(g, &hi, 2);
    let hi = g.mul_scalar(&hi, 2.0);
    let sum = g.add(&lo, &hi);
    let c = g.mul_scalar(&sum, 0.5);
    let diff = g.sub(&hi, &lo);
    let hw = g.mul_scalar(&diff, 0.5);
    let minhw = g.scalar_f32((n - 1) as f32 * 0.5);
    let hw = g.node("Max", &[&hw, &minhw], vec![]);
    let lo = g.sub(&c, &hw);
    let hi = g.add(&c, &hw);
    let nlo = g.mul_scalar(&lo, -1.0);
    let under = g.add_scalar(&nlo, -lim);
    let under = g.node("Relu", &[&under], vec![]);
    let over = g.add_scalar(&hi, -lim);
    let over = g.node("Relu", &[&over], vec![]);
    let shift = g.sub(&under, &over);
    let lmin = g.scalar_f32(-lim);
    let lmax = g.scalar_f32(lim);
    let clamp = |g: &mut GraphBuilder, x: &str| {
        let a = g.node("Max", &[x, &lmin], vec![]);
        g.node("Min", &[&a, &lmax], vec![])
    };
    let lo = g.add(&lo, &shift);
    let lo = clamp(g, &lo);
    let hi = g.add(&hi, &shift);
    let hi = clamp(g, &hi);
    let ks: Vec<f32> = (0..n).map(|k| k as f32 / (n - 1) as f32).collect();
    let ks = g.const_f32(&[1, n as i64, 1, 1], &ks);
    let span = g.sub(&hi, &lo);
    let steps = g.mul(&span, &ks);
    g.add(&lo, &steps)
}
