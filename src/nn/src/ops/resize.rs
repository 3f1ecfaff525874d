//! Resizing and padding: bilinear upsampling with a backward (candle 0.11 has none), padding to
//! a size multiple and cropping back.

use candle_core::{Result, Tensor};
use cbem_export::{Attr, GraphBuilder};

/// Source index pairs and weights of linear upsampling by an integer factor with half-pixel
/// centres and edge clamping (ONNX Resize linear / half_pixel; PyTorch align_corners=False).
fn linear_taps(n_in: usize, factor: usize) -> (Vec<u32>, Vec<u32>, Vec<f32>) {
    let n_out = n_in * factor;
    let mut i0 = Vec::with_capacity(n_out);
    let mut i1 = Vec::with_capacity(n_out);
    let mut wt = Vec::with_capacity(n_out);
    for o in 0..n_out {
        let x = ((o as f32 + 0.5) / factor as f32 - 0.5).clamp(0.0, (n_in - 1) as f32);
        let f = x.floor();
        let a = f as usize;
        let b = (a + 1).min(n_in - 1);
        i0.push(a as u32);
        i1.push(b as u32);
        wt.push(x - f);
    }
    (i0, i1, wt)
}

pub(crate) fn upsample_dim(x: &Tensor, dim: usize, factor: usize) -> Result<Tensor> {
    let n = x.dim(dim)?;
    let (i0, i1, w) = linear_taps(n, factor);
    let dev = x.device();
    let len = i0.len();
    let a = x.index_select(&Tensor::from_vec(i0, len, dev)?, dim)?;
    let b = x.index_select(&Tensor::from_vec(i1, len, dev)?, dim)?;
    let mut shape = vec![1usize; x.rank()];
    shape[dim] = len;
    let w = Tensor::from_vec(w, shape, dev)?.to_dtype(x.dtype())?;
    // a + w (b - a)
    a.broadcast_add(&(b - &a)?.broadcast_mul(&w)?)
}

/// Differentiable bilinear upsampling of [B, C, H, W] by an integer factor, matching ONNX Resize
/// (linear, half_pixel) in the forward pass.
pub fn upsample_bilinear(x: &Tensor, factor: usize) -> Result<Tensor> {
    let y = upsample_dim(x, 3, factor)?;
    upsample_dim(&y, 2, factor)
}

/// ONNX emission of [`upsample_bilinear`].
pub fn emit_upsample_bilinear(g: &mut GraphBuilder, x: &str, factor: usize) -> String {
    let f = factor as f32;
    let scales = g.const_f32(&[4], &[1.0, 1.0, f, f]);
    g.node(
        "Resize",
        &[x, "", &scales],
        vec![
            Attr::Str("mode", "linear".into()),
            Attr::Str("coordinate_transformation_mode", "half_pixel".into()),
        ],
    )
}

/// Pads the bottom and right of [B, C, H, W] by edge replication up to a multiple of `m`.
pub fn pad_to_multiple(x: &Tensor, m: usize) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let ph = (m - h % m) % m;
    let pw = (m - w % m) % m;
    let mut y = x.clone();
    if ph > 0 {
        y = y.pad_with_same(2, 0, ph)?;
    }
    if pw > 0 {
        y = y.pad_with_same(3, 0, pw)?;
    }
    Ok(y)
}

/// ONNX emission of [`pad_to_multiple`]: pad amounts computed from the input's dynamic shape.
pub fn emit_pad_to_multiple(g: &mut GraphBuilder, x: &str, m: usize) -> String {
    let shape = g.node("Shape", &[x], vec![]);
    let hw = g.slice(&shape, &[2], &[4], &[0]);
    let mm = g.const_i64(&[m as i64]);
    let r = g.node("Mod", &[&hw, &mm], vec![]);
    let t = g.sub(&mm, &r);
    let pad_hw = g.node("Mod", &[&t, &mm], vec![]);
    let zeros = g.const_i64(&[0, 0, 0, 0, 0, 0]);
    let pads = g.concat(&[&zeros, &pad_hw], 0);
    g.node("Pad", &[x, &pads], vec![Attr::Str("mode", "edge".into())])
}

/// ONNX emission of the final crop of [B, C, Hp, Wp] back to the H and W of `like`.
pub fn emit_crop_like(g: &mut GraphBuilder, x: &str, like: &str) -> String {
    let shape = g.node("Shape", &[like], vec![]);
    let hw = g.slice(&shape, &[2], &[4], &[0]);
    let starts = g.const_i64(&[0, 0]);
    let axes = g.const_i64(&[2, 3]);
    g.node("Slice", &[x, &starts, &hw, &axes], vec![])
}
