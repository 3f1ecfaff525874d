//! Cost-volume building blocks: integer shifts along x and group-wise correlation.

use candle_core::{Result, Tensor, D};
use cbem_export::{Attr, GraphBuilder};

/// Shifts an [.., W] tensor right by `s` pixels (negative: left), filling with zeros:
/// out(x) = in(x - s). This is how the right features are aligned for integer hypotheses.
pub fn shift_x(x: &Tensor, s: i64) -> Result<Tensor> {
    let w = x.dim(D::Minus1)?;
    let n = s.unsigned_abs() as usize;
    if n == 0 {
        return Ok(x.clone());
    }
    if n >= w {
        return x.zeros_like();
    }
    if s > 0 {
        x.narrow(D::Minus1, 0, w - n)?
            .pad_with_zeros(D::Minus1, n, 0)
    } else {
        x.narrow(D::Minus1, n, w - n)?
            .pad_with_zeros(D::Minus1, 0, n)
    }
}

/// ONNX emission of [`shift_x`] on a 4-D tensor (Pad + Slice with dynamic width).
pub fn emit_shift_x(g: &mut GraphBuilder, x: &str, s: i64) -> String {
    if s == 0 {
        return x.to_string();
    }
    let n = s.abs();
    let pads = if s > 0 {
        [0, 0, 0, n, 0, 0, 0, 0]
    } else {
        [0, 0, 0, 0, 0, 0, 0, n]
    };
    let p = g.const_i64(&pads);
    let padded = g.node("Pad", &[x, &p], vec![Attr::Str("mode", "constant".into())]);
    if s > 0 {
        g.slice(&padded, &[0], &[-n], &[3])
    } else {
        g.slice(&padded, &[n], &[i64::MAX], &[3])
    }
}

/// Group-wise correlation: the mean over each group's channels of left * right.
/// [B, C, H, W] x2 -> [B, G, H, W].
pub fn group_corr(l: &Tensor, r: &Tensor, groups: usize) -> Result<Tensor> {
    let (b, c, h, w) = l.dims4()?;
    (l * r)?.reshape((b, groups, c / groups, h, w))?.mean(2)
}

/// ONNX emission of [`group_corr`]: Mul then a fixed grouped 1x1 Conv that averages each group.
pub fn emit_group_corr(
    g: &mut GraphBuilder,
    l: &str,
    r: &str,
    channels: usize,
    groups: usize,
) -> String {
    let per = channels / groups;
    let prod = g.mul(l, r);
    let w = g.const_f32(
        &[groups as i64, per as i64, 1, 1],
        &vec![1.0 / per as f32; channels],
    );
    g.node(
        "Conv",
        &[&prod, &w],
        vec![
            Attr::Int("group", groups as i64),
            Attr::Ints("kernel_shape", vec![1, 1]),
        ],
    )
}

/// Group-wise correlation of left features [B, C, 1, H, W] with warped right features
/// [B, C, D, H, W]: [B, G, D, H, W].
pub fn group_corr5(l: &Tensor, r: &Tensor, groups: usize) -> Result<Tensor> {
    let (b, c, d, h, w) = r.dims5()?;
    l.broadcast_mul(r)?
        .reshape((b, groups, c / groups, d, h, w))?
        .mean(2)
}

/// ONNX emission of [`group_corr5`]: Mul then a fixed grouped 1x1x1 Conv averaging each group.
pub fn emit_group_corr5(
    g: &mut GraphBuilder,
    l: &str,
    r: &str,
    channels: usize,
    groups: usize,
) -> String {
    let per = channels / groups;
    let prod = g.mul(l, r);
    let w = g.const_f32(
        &[groups as i64, per as i64, 1, 1, 1],
        &vec![1.0 / per as f32; channels],
    );
    g.node(
        "Conv",
        &[&prod, &w],
        vec![
            Attr::Int("group", groups as i64),
            Attr::Ints("kernel_shape", vec![1, 1, 1]),
        ],
    )
}
