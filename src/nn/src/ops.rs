//! Differentiable tensor operations the model and the losses need beyond candle's own, each with
//! the ONNX emission that computes the same thing (where the op appears in an exported graph).
//!
//! candle 0.11 has no conv3d and no backward for bilinear upsampling (SPEC §8); the versions here
//! are built from ops that do have a backward.

use candle_core::{DType, Result, Tensor, D};
use cbem_core::contract::STD_EPS;
use cbem_export::{Attr, GraphBuilder};

/// Which convolution implementation the model uses: the project's kernels (default) or candle's
/// built-in conv2d (with conv3d as depth taps stacked into one conv2d), kept as the "before"
/// column of `cbem bench`. Chosen once per process from `CBEM_CONV=candle`.
pub fn candle_convs() -> bool {
    static CANDLE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *CANDLE.get_or_init(|| std::env::var("CBEM_CONV").is_ok_and(|v| v == "candle"))
}

fn add_bias(y: Tensor, b: Option<&Tensor>, rank: usize) -> Result<Tensor> {
    match b {
        None => Ok(y),
        Some(b) => {
            let mut shape = vec![1usize; rank];
            shape[1] = b.dim(0)?;
            y.broadcast_add(&b.reshape(shape)?)
        }
    }
}

/// 2-D convolution, NCHW, zero padding, optional bias: the single entry point for every 2-D conv
/// of the model. It runs the project's CPU kernels (`cbem-kernels`: implicit GEMM forward and
/// GEMM-class gradients as candle custom ops), many times faster than candle's own conv2d and
/// its naive transposed-conv backward on the model's layer shapes.
pub fn conv2d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    pad: usize,
) -> Result<Tensor> {
    if candle_convs() {
        return add_bias(x.conv2d(w, pad, stride, 1, 1)?, b, 4);
    }
    cbem_kernels::conv2d(x, w, b, cbem_kernels::Conv2dParams::new(stride, pad))
}

/// 3-D convolution, NCDHW, zero padding in all three dimensions, optional bias, through the
/// project's kernels (candle 0.11 has no conv3d; SPEC §8).
pub fn conv3d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    pad: usize,
) -> Result<Tensor> {
    if candle_convs() && stride == 1 {
        return add_bias(conv3d_stacked(x, w, pad)?, b, 5);
    }
    cbem_kernels::conv3d(x, w, b, cbem_kernels::Conv3dParams::new(stride, pad))
}

/// Stride-1 conv3d from candle's conv2d: the kd depth-shifted slices of the input stacked into
/// channels (SPEC §8). Exact, but slow; the reference path of `CBEM_CONV=candle`.
pub fn conv3d_stacked(x: &Tensor, w: &Tensor, pad: usize) -> Result<Tensor> {
    let (b, c, d, h, wd) = x.dims5()?;
    let (o, ci, kd, kh, kw) = w.dims5()?;
    let xp = if pad > 0 {
        x.pad_with_zeros(2, pad, pad)?
    } else {
        x.clone()
    };
    let dout = d + 2 * pad + 1 - kd;
    let taps: Vec<Tensor> = (0..kd)
        .map(|k| xp.narrow(2, k, dout))
        .collect::<Result<_>>()?;
    let stacked = Tensor::stack(&taps, 2)?
        .permute(vec![0usize, 3, 1, 2, 4, 5])?
        .contiguous()?
        .reshape((b * dout, c * kd, h, wd))?;
    let y = stacked.conv2d(&w.reshape((o, ci * kd, kh, kw))?, pad, 1, 1, 1)?;
    let (_, _, ho, wo) = y.dims4()?;
    y.reshape((b, dout, o, ho, wo))?
        .permute((0, 2, 1, 3, 4))?
        .contiguous()
}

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

fn upsample_dim(x: &Tensor, dim: usize, factor: usize) -> Result<Tensor> {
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

/// Samples `img` [B, C, H, W] at x - disp (disp [B, 1, H, W], pixels) with linear interpolation
/// along x: the left view reconstructed from the right one, I~l(x) = Ir(x - d). Returns the warped
/// image and a 0/1 mask [B, 1, H, W] of samples that fall inside the image. The gradient flows to
/// `disp` through the interpolation weights.
pub fn warp_x(img: &Tensor, disp: &Tensor) -> Result<(Tensor, Tensor)> {
    let (b, c, h, w) = img.dims4()?;
    let dev = img.device();
    let xs = Tensor::arange(0f32, w as f32, dev)?.reshape((1, 1, 1, w))?;
    let pos = xs.broadcast_sub(disp)?;
    let pos_c = pos.detach();
    let x0 = pos_c.floor()?;
    let frac = (&pos - &x0)?;
    let x0c = x0.clamp(0f32, (w - 1) as f32)?;
    let x1c = (&x0 + 1.0)?.clamp(0f32, (w - 1) as f32)?;
    let idx0 = x0c
        .to_dtype(DType::U32)?
        .broadcast_as((b, c, h, w))?
        .contiguous()?;
    let idx1 = x1c
        .to_dtype(DType::U32)?
        .broadcast_as((b, c, h, w))?
        .contiguous()?;
    let g0 = img.gather(&idx0, 3)?;
    let g1 = img.gather(&idx1, 3)?;
    let frac = frac.broadcast_as((b, c, h, w))?;
    let out = (&g0 + (&g1 - &g0)?.mul(&frac)?)?;
    let inside = pos_c
        .ge(0f32)?
        .to_dtype(DType::F32)?
        .mul(&pos_c.le((w - 1) as f32)?.to_dtype(DType::F32)?)?;
    Ok((out, inside))
}

/// 3-D transposed convolution, NCDHW, weight [cin, cout, k, k, k], optional bias, through the
/// project's kernels; used with `(stride 2, pad 1, output pad 1)` it doubles D, H and W exactly
/// as ONNX ConvTranspose does with the same attributes.
pub fn conv_transpose3d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    pad: usize,
    out_pad: usize,
) -> Result<Tensor> {
    cbem_kernels::conv_transpose3d(
        x,
        w,
        b,
        cbem_kernels::ConvTranspose3dParams::new(stride, pad, out_pad),
    )
}

/// Mirrors [B, C, H, W] along x. Used to get the right view's disparity from the same network:
/// run it on (flip(right), flip(left)) and flip the result back (the sign stays).
pub fn flip_x(x: &Tensor) -> Result<Tensor> {
    let w = x.dim(D::Minus1)?;
    let idx: Vec<u32> = (0..w as u32).rev().collect();
    x.index_select(&Tensor::from_vec(idx, w, x.device())?, 3)
}

/// Warps right features [B, C, H, W] by per-pixel float hypotheses `disp` [B, D, H, W] (pixels
/// of this resolution): out[b, c, k, y, x] = f[b, c, y, x - disp[b, k, y, x]] with linear
/// interpolation along x, taps outside the image counted as zero. Returns [B, C, D, H, W].
/// Hypotheses stay float, so the gradient reaches `disp` through the interpolation weights (and
/// from there the learnable range scalars, which CFNet's integer cast cut off).
pub fn warp_features(f: &Tensor, disp: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = f.dims4()?;
    let dn = disp.dim(1)?;
    let dev = f.device();
    let xs = Tensor::arange(0f32, w as f32, dev)?
        .to_dtype(disp.dtype())?
        .reshape((1, 1, 1, w))?;
    let pos = xs.broadcast_sub(disp)?;
    let x0 = pos.detach().floor()?;
    let frac = (&pos - &x0)?;
    let x1 = (&x0 + 1.0)?;
    let hi = (w - 1) as f64;
    let x0c = x0.clamp(0f64, hi)?;
    let x1c = x1.clamp(0f64, hi)?;
    // a tap is kept only where clamping left it alone: zero padding outside the image
    let v0 = x0.eq(&x0c)?.to_dtype(f.dtype())?;
    let v1 = x1.eq(&x1c)?.to_dtype(f.dtype())?;
    let w0 = ((1.0 - &frac)? * v0)?.unsqueeze(1)?;
    let w1 = (frac * v1)?.unsqueeze(1)?;
    let shape = (b, c, dn, h, w);
    let idx = |x: &Tensor| -> Result<Tensor> {
        x.to_dtype(DType::U32)?
            .unsqueeze(1)?
            .broadcast_as(shape)?
            .contiguous()
    };
    let src = f.unsqueeze(2)?.broadcast_as(shape)?.contiguous()?;
    let g0 = src.gather(&idx(&x0c)?, 4)?;
    let g1 = src.gather(&idx(&x1c)?, 4)?;
    g0.broadcast_mul(&w0)? + g1.broadcast_mul(&w1)?
}

/// ONNX emission of [`warp_features`]: Floor, Min/Max clamping, GatherElements along x on the
/// features expanded over the hypotheses, and the same weights (exact, runs on every backend).
/// `channels` and `hyps` are the static C and D.
pub fn emit_warp_features(
    g: &mut GraphBuilder,
    f: &str,
    disp: &str,
    channels: usize,
    hyps: usize,
) -> String {
    let shape = g.node("Shape", &[f], vec![]);
    let w_i = g.slice(&shape, &[3], &[4], &[0]);
    let w_f = g.node("Cast", &[&w_i], vec![Attr::Int("to", 1)]);
    let w_s = g.squeeze(&w_f, &[0]);
    let zero = g.scalar_f32(0.0);
    let one = g.scalar_f32(1.0);
    let xs = g.node("Range", &[&zero, &w_s, &one], vec![]);
    let pos = g.sub(&xs, disp);
    let x0 = g.node("Floor", &[&pos], vec![]);
    let frac = g.sub(&pos, &x0);
    let x1 = g.add(&x0, &one);
    let hi = g.sub(&w_f, &one);
    let clamp = |g: &mut GraphBuilder, x: &str| {
        let lo = g.node("Max", &[x, &zero], vec![]);
        g.node("Min", &[&lo, &hi], vec![])
    };
    let x0c = clamp(g, &x0);
    let x1c = clamp(g, &x1);
    let valid = |g: &mut GraphBuilder, a: &str, b: &str| {
        let e = g.node("Equal", &[a, b], vec![]);
        g.node("Cast", &[&e], vec![Attr::Int("to", 1)])
    };
    let v0 = valid(g, &x0, &x0c);
    let v1 = valid(g, &x1, &x1c);
    let omf = g.sub(&one, &frac);
    let w0 = g.mul(&omf, &v0);
    let w1 = g.mul(&frac, &v1);
    let w0 = g.unsqueeze(&w0, &[1]);
    let w1 = g.unsqueeze(&w1, &[1]);
    let over_c = g.const_i64(&[1, channels as i64, 1, 1, 1]);
    let over_d = g.const_i64(&[1, 1, hyps as i64, 1, 1]);
    let fu = g.unsqueeze(f, &[2]);
    let src = g.node("Expand", &[&fu, &over_d], vec![]);
    let gather = |g: &mut GraphBuilder, x: &str| {
        let i = g.node("Cast", &[x], vec![Attr::Int("to", 7)]);
        let i = g.unsqueeze(&i, &[1]);
        let i = g.node("Expand", &[&i, &over_c], vec![]);
        g.node("GatherElements", &[&src, &i], vec![Attr::Int("axis", 4)])
    };
    let g0 = gather(g, &x0c);
    let g1 = gather(g, &x1c);
    let a = g.mul(&g0, &w0);
    let b = g.mul(&g1, &w1);
    g.add(&a, &b)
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

/// Hypotheses of a refinement stage (SPEC §3). From the previous stage's estimate `d` and
/// uncertainty `sigma` ([B, 1, h, w], previous-scale pixels) and the learnable scalars `s`,
/// `eps` ([1]): the range d ± ((s + 1) sigma + eps) is upsampled x2 bilinearly (values x2), widened
/// symmetrically to at least `n - 1` px (one pixel between hypotheses), shifted inside
/// [-lim, lim] where it pokes out and then clamped there (shifting first keeps its width, unlike
/// an independent clamp of both ends, CFNet issue 23). Returns `n` float hypotheses
/// lo + k (hi - lo) / (n - 1), k = 0..n-1, [B, n, 2h, 2w].
pub fn refine_hypotheses(
    d: &Tensor,
    sigma: &Tensor,
    s: &Tensor,
    eps: &Tensor,
    n: usize,
    lim: f32,
) -> Result<Tensor> {
    let half = sigma
        .broadcast_mul(&(s + 1.0)?.reshape((1, 1, 1, 1))?)?
        .broadcast_add(&eps.reshape((1, 1, 1, 1))?)?;
    let lo = (upsample_bilinear(&(d - &half)?, 2)? * 2.0)?;
    let hi = (upsample_bilinear(&(d + &half)?, 2)? * 2.0)?;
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

/// ONNX emission of [`refine_hypotheses`]; `s` and `eps` are the names of [1] initializers.
pub fn emit_refine_hypotheses(
    g: &mut GraphBuilder,
    d: &str,
    sigma: &str,
    s: &str,
    eps: &str,
    n: usize,
    lim: f32,
) -> String {
    let s1 = g.add_scalar(s, 1.0);
    let half = g.mul(sigma, &s1);
    let half = g.add(&half, eps);
    let lo = g.sub(d, &half);
    let hi = g.add(d, &half);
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// Largest absolute element of an f32 tensor.
    fn max_abs(t: Tensor) -> f32 {
        t.abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    /// Evaluates `emit_standardize` and `emit_standardize_with` side by side (candle-onnx) with
    /// the stats input left at its default or, as an initializer, set to `stats`.
    fn eval_standardize_graphs(x: &Tensor, stats: [f32; 3]) -> (Vec<f32>, Vec<f32>) {
        let mut g = GraphBuilder::new("t");
        let dims: Vec<cbem_export::Dim> = vec![1.into(), 1.into(), "H".into(), "W".into()];
        let xi = g.input("x", &dims);
        let st = Tensor::new(&[stats], x.device()).unwrap();
        let si = g
            .input_with_default("stats", &[1.into(), 3.into()], &st)
            .unwrap();
        let old = emit_standardize(&mut g, &xi);
        let new = emit_standardize_with(&mut g, &xi, &si);
        g.output(&old, "old", &dims);
        g.output(&new, "new", &dims);
        let model = g.finish("test");
        let inputs = std::collections::HashMap::from([("x".to_string(), x.clone())]);
        let out = cbem_export::candle_onnx::simple_eval(&model, inputs).unwrap();
        let v = |n: &str| out[n].flatten_all().unwrap().to_vec1::<f32>().unwrap();
        (v("old"), v("new"))
    }

    #[test]
    fn standardize_with_default_stats_is_bit_identical_to_per_image() {
        let dev = Device::Cpu;
        let x = Tensor::rand(0.2f32, 0.5, (1, 1, 19, 23), &dev).unwrap();
        let (old, new) = eval_standardize_graphs(&x, [0.0, 1.0, 0.0]);
        assert_eq!(old, new);
        let c: Vec<f32> = standardize_with(&x, None)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let worst = c
            .iter()
            .zip(&old)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(worst < 1e-5, "candle vs graph {worst}");
    }

    #[test]
    fn standardize_with_given_stats_uses_them() {
        let dev = Device::Cpu;
        let x = Tensor::rand(0f32, 1., (1, 1, 8, 9), &dev).unwrap();
        let (_, new) = eval_standardize_graphs(&x, [0.25, 0.5, 1.0]);
        let want: Vec<f32> = x
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .map(|v| (v - 0.25) / (0.5f32 + 1e-3))
            .collect();
        let c: Vec<f32> = standardize_with(&x, Some((0.25, 0.5)))
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for ((g, w), c) in new.iter().zip(&want).zip(&c) {
            assert!((g - w).abs() < 1e-6 && (c - w).abs() < 1e-6, "{g} {c} {w}");
        }
    }

    fn naive_conv3d(
        x: &[f32],
        dims: (usize, usize, usize, usize, usize),
        w: &[f32],
        o: usize,
    ) -> Vec<f32> {
        let (b, c, d, h, wd) = dims;
        let mut out = vec![0f32; b * o * d * h * wd];
        for bi in 0..b {
            for oi in 0..o {
                for z in 0..d {
                    for y in 0..h {
                        for xx in 0..wd {
                            let mut s = 0f32;
                            for ci in 0..c {
                                for kz in 0..3 {
                                    for ky in 0..3 {
                                        for kx in 0..3 {
                                            let (zz, yy, xw) = (z + kz, y + ky, xx + kx);
                                            if zz < 1
                                                || yy < 1
                                                || xw < 1
                                                || zz > d
                                                || yy > h
                                                || xw > wd
                                            {
                                                continue;
                                            }
                                            let iv = x[(((bi * c + ci) * d + zz - 1) * h + yy - 1)
                                                * wd
                                                + xw
                                                - 1];
                                            let wv =
                                                w[(((oi * c + ci) * 3 + kz) * 3 + ky) * 3 + kx];
                                            s += iv * wv;
                                        }
                                    }
                                }
                            }
                            out[(((bi * o + oi) * d + z) * h + y) * wd + xx] = s;
                        }
                    }
                }
            }
        }
        out
    }

    #[test]
    fn conv3d_matches_a_naive_loop() {
        let dev = Device::Cpu;
        let dims = (2, 3, 5, 6, 7);
        let x = Tensor::randn(0f32, 1., (2, 3, 5, 6, 7), &dev).unwrap();
        let w = Tensor::randn(0f32, 1., (4, 3, 3, 3, 3), &dev).unwrap();
        let y = conv3d(&x, &w, None, 1, 1).unwrap();
        assert_eq!(y.dims(), &[2, 4, 5, 6, 7]);
        let want = naive_conv3d(
            &x.flatten_all().unwrap().to_vec1().unwrap(),
            dims,
            &w.flatten_all().unwrap().to_vec1().unwrap(),
            4,
        );
        let got: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
        let max = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        // f32 sums of 81 products of unit normals: 1e-4 absolute is ~1e-6 relative.
        assert!(max < 1e-4, "max abs diff {max}");
    }

    #[test]
    fn conv2d_matches_candle_for_strides_and_odd_sizes() {
        let dev = Device::Cpu;
        for (stride, pad, k, h, w) in [
            (1usize, 1usize, 3usize, 13usize, 17usize),
            (2, 1, 3, 13, 17),
            (2, 1, 3, 16, 12),
            (1, 0, 1, 5, 7),
        ] {
            let x = Tensor::randn(0f32, 1., (2, 5, h, w), &dev).unwrap();
            let wt = Tensor::randn(0f32, 1., (4, 5, k, k), &dev).unwrap();
            let want = x.conv2d(&wt, pad, stride, 1, 1).unwrap();
            let got = conv2d(&x, &wt, None, stride, pad).unwrap();
            assert_eq!(got.dims(), want.dims());
            let diff = max_abs((got - want).unwrap());
            // sums of 45 unit-normal products: 1e-4 absolute is ~1e-6 relative
            assert!(diff < 1e-4, "stride {stride} k {k}: {diff}");
        }
    }

    #[test]
    fn conv2d_gradients_match_finite_differences() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f64, 1., (1, 2, 5, 6), &dev).unwrap()).unwrap();
        let w = Var::from_tensor(&Tensor::randn(0f64, 1., (3, 2, 3, 3), &dev).unwrap()).unwrap();
        let target = Tensor::randn(0f64, 1., (1, 3, 3, 3), &dev).unwrap();
        let f = |x: &Tensor, w: &Tensor| {
            conv2d(x, w, None, 2, 1)
                .unwrap()
                .mul(&target)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        let y = conv2d(x.as_tensor(), w.as_tensor(), None, 2, 1)
            .unwrap()
            .mul(&target)
            .unwrap()
            .sum_all()
            .unwrap();
        let g = y.backward().unwrap();
        for (var, other_is_x) in [(&x, false), (&w, true)] {
            let grad: Vec<f64> = g
                .get(var)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let base: Vec<f64> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            for i in [0usize, 7, base.len() - 1] {
                let eps = 1e-6;
                let bump = |e: f64| {
                    let mut v = base.clone();
                    v[i] += e;
                    let t = Tensor::from_vec(v, var.shape(), &dev).unwrap();
                    if other_is_x {
                        f(x.as_tensor(), &t)
                    } else {
                        f(&t, w.as_tensor())
                    }
                };
                let fd = (bump(eps) - bump(-eps)) / (2.0 * eps);
                assert!(
                    (fd - grad[i]).abs() < 1e-6 * (1.0 + fd.abs()),
                    "fd {fd} vs {}",
                    grad[i]
                );
            }
        }
    }

    #[test]
    fn stacked_conv3d_reference_matches_the_kernels() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1., (1, 4, 6, 5, 7), &dev).unwrap();
        let w = Tensor::randn(0f32, 1., (3, 4, 3, 3, 3), &dev).unwrap();
        let a = conv3d_stacked(&x, &w, 1).unwrap();
        let b = cbem_kernels::conv3d(&x, &w, None, cbem_kernels::Conv3dParams::new(1, 1)).unwrap();
        let diff = max_abs((a - b).unwrap());
        assert!(diff < 1e-4, "{diff}");
    }

    #[test]
    fn shift_x_moves_content_and_zero_fills() {
        let dev = Device::Cpu;
        let x = Tensor::new(&[[[[1f32, 2., 3., 4.]]]], &dev).unwrap();
        let r: Vec<f32> = shift_x(&x, 1)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(r, vec![0., 1., 2., 3.]);
        let l: Vec<f32> = shift_x(&x, -2)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(l, vec![3., 4., 0., 0.]);
    }

    #[test]
    fn upsample_matches_known_values_and_has_gradient() {
        let dev = Device::Cpu;
        let v = Var::new(&[[[[0f32, 2.]]]], &dev).unwrap();
        let y = upsample_dim(v.as_tensor(), 3, 2).unwrap();
        let got: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
        // half-pixel: outputs at x = -0.25 (clamped to 0), 0.25, 0.75, 1.25 (clamped to 1)
        assert_eq!(got, vec![0., 0.5, 1.5, 2.]);
        let g = y.sum_all().unwrap().backward().unwrap();
        let gv: Vec<f32> = g.get(&v).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(gv, vec![2., 2.]);
    }

    #[test]
    fn warp_by_true_shift_reconstructs_and_gradient_matches_finite_difference() {
        let dev = Device::Cpu;
        let right: Vec<f32> = (0..16).map(|i| ((i as f32) * 0.7).sin()).collect();
        let r = Tensor::from_vec(right.clone(), (1, 1, 1, 16), &dev).unwrap();
        let d = Var::new(&[[[[2.5f32; 16]]]], &dev).unwrap();
        let (out, mask) = warp_x(&r, d.as_tensor()).unwrap();
        let o: Vec<f32> = out.flatten_all().unwrap().to_vec1().unwrap();
        let m: Vec<f32> = mask.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(m[2], 0.0);
        assert_eq!(m[3], 1.0);
        let want = 0.5 * (right[7] + right[8]); // x = 10 samples 7.5
        assert!((o[10] - want).abs() < 1e-6);
        // d out[10] / d d[10] = -(r[8] - r[7])
        let loss = out.narrow(3, 10, 1).unwrap().sum_all().unwrap();
        let g = loss.backward().unwrap();
        let gd: Vec<f32> = g.get(&d).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert!((gd[10] + (right[8] - right[7])).abs() < 1e-5, "{}", gd[10]);
    }

    #[test]
    fn soft_argmin_of_a_peaked_cost_is_its_hypothesis() {
        let dev = Device::Cpu;
        let cost = Tensor::new(&[50f32, 0., 50., 50.], &dev)
            .unwrap()
            .reshape((1, 4, 1, 1))
            .unwrap();
        let hyps = Tensor::new(&[-2f32, -1., 0., 1.], &dev).unwrap();
        let (d, s) = soft_argmin(&cost, &hyps).unwrap();
        let d: f32 = d.flatten_all().unwrap().to_vec1::<f32>().unwrap()[0];
        let s: f32 = s.flatten_all().unwrap().to_vec1::<f32>().unwrap()[0];
        assert!((d + 1.0).abs() < 1e-5);
        assert!(s < 1e-2);
    }

    /// Central finite differences of a scalar function of one f64 tensor at a few entries,
    /// against the autograd gradient.
    fn fd_check(x: &Tensor, f: impl Fn(&Tensor) -> Tensor, entries: &[usize]) {
        let var = Var::from_tensor(x).unwrap();
        let g = f(var.as_tensor()).backward().unwrap();
        let grad: Vec<f64> = g
            .get(&var)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let base: Vec<f64> = x.flatten_all().unwrap().to_vec1().unwrap();
        for &i in entries {
            let e = 1e-6;
            let at = |delta: f64| {
                let mut v = base.clone();
                v[i] += delta;
                let t = Tensor::from_vec(v, x.shape(), x.device()).unwrap();
                f(&t).to_scalar::<f64>().unwrap()
            };
            let fd = (at(e) - at(-e)) / (2.0 * e);
            assert!(
                (fd - grad[i]).abs() < 1e-6 * (1.0 + fd.abs()),
                "entry {i}: fd {fd} vs autograd {}",
                grad[i]
            );
        }
    }

    #[test]
    fn feature_warp_gradients_match_finite_differences() {
        let dev = Device::Cpu;
        let f = Tensor::randn(0f64, 1., (1, 3, 2, 9), &dev).unwrap();
        // fractional hypotheses away from integers, some reaching outside the image
        let d = (Tensor::rand(-3f64, 10., (1, 4, 2, 9), &dev)
            .unwrap()
            .floor()
            .unwrap()
            + 0.37)
            .unwrap();
        let target = Tensor::randn(0f64, 1., (1, 3, 4, 2, 9), &dev).unwrap();
        let loss = |out: Tensor| out.mul(&target).unwrap().sum_all().unwrap();
        fd_check(
            &d,
            |t| loss(warp_features(&f, t).unwrap()),
            &[0, 5, 17, 40, 71],
        );
        fd_check(&f, |t| loss(warp_features(t, &d).unwrap()), &[0, 8, 20, 53]);
    }

    #[test]
    fn warp_features_matches_the_image_warp_per_hypothesis() {
        let dev = Device::Cpu;
        let f = Tensor::randn(0f32, 1., (2, 3, 4, 11), &dev).unwrap();
        let d = Tensor::rand(-2f32, 6., (2, 1, 4, 11), &dev).unwrap();
        let a = warp_features(&f, &d).unwrap().squeeze(2).unwrap();
        let (b, inside) = warp_x(&f, &d).unwrap();
        // warp_x clamps at the border, warp_features zero-pads: compare inside the image
        let diff = max_abs((a - b).unwrap().broadcast_mul(&inside).unwrap());
        assert!(diff < 1e-6, "{diff}");
    }

    #[test]
    fn bilinear_upsampling_gradient_matches_finite_differences() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f64, 1., (1, 2, 3, 5), &dev).unwrap();
        let target = Tensor::randn(0f64, 1., (1, 2, 12, 20), &dev).unwrap();
        fd_check(
            &x,
            |t| {
                upsample_bilinear(t, 4)
                    .unwrap()
                    .mul(&target)
                    .unwrap()
                    .sum_all()
                    .unwrap()
            },
            &[0, 4, 7, 14, 29],
        );
    }

    #[test]
    fn hypotheses_are_ordered_inside_the_range_and_differentiable_in_s_and_eps() {
        let dev = Device::Cpu;
        let d = Tensor::new(&[[[[0.5f64, -3.9], [3.0, 1.0]]]], &dev).unwrap();
        let sigma = Tensor::new(&[[[[2.0f64, 0.1], [1.5, 3.0]]]], &dev).unwrap();
        let n = 6;
        let lim = 8.0f32;
        let zero = Tensor::new(&[0f64], &dev).unwrap();
        let h = refine_hypotheses(&d, &sigma, &zero, &zero, n, lim).unwrap();
        assert_eq!(h.dims(), &[1, n, 4, 4]);
        let v: Vec<f64> = h.flatten_all().unwrap().to_vec1().unwrap();
        for p in 0..16 {
            let col: Vec<f64> = (0..n).map(|k| v[k * 16 + p]).collect();
            assert!(col.windows(2).all(|w| w[1] >= w[0] + 1.0 - 1e-6), "{col:?}");
            assert!(col.iter().all(|x| x.abs() <= lim as f64 + 1e-9), "{col:?}");
        }
        // s and eps reach the hypotheses wherever the range is wider than n - 1 px
        let target = Tensor::randn(0f64, 1., (1, n, 4, 4), &dev).unwrap();
        let s0 = Tensor::new(&[0.2f64], &dev).unwrap();
        let e0 = Tensor::new(&[0.1f64], &dev).unwrap();
        let f = |s: &Tensor, e: &Tensor| {
            refine_hypotheses(&d, &sigma, s, e, n, lim)
                .unwrap()
                .mul(&target)
                .unwrap()
                .sum_all()
                .unwrap()
        };
        fd_check(&s0, |t| f(t, &e0), &[0]);
        fd_check(&e0, |t| f(&s0, t), &[0]);
        let sv = Var::from_tensor(&s0).unwrap();
        let g = f(sv.as_tensor(), &e0).backward().unwrap();
        let gs = g.get(&sv).unwrap().to_vec1::<f64>().unwrap()[0];
        assert!(gs.abs() > 1e-3, "{gs}");
    }
}
