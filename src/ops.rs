//! Differentiable tensor operations the model and the losses need beyond candle's own, each with
//! the ONNX emission that computes the same thing (where the op appears in an exported graph).
//!
//! candle 0.11 has no conv3d and no backward for bilinear upsampling (SPEC §8); the versions here
//! are built from ops that do have a backward.

use candle_core::{DType, Result, Tensor, D};
use cbem_export::{Attr, GraphBuilder};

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
    cbem_kernels::conv3d(x, w, b, cbem_kernels::Conv3dParams::new(stride, pad))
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
    xc.broadcast_div(&(var.sqrt()? + 1e-3)?)
}

/// ONNX emission of [`standardize`].
pub fn emit_standardize(g: &mut GraphBuilder, x: &str) -> String {
    let mean = g.reduce_mean(x, &[2, 3]);
    let xc = g.sub(x, &mean);
    let sq = g.mul(&xc, &xc);
    let var = g.reduce_mean(&sq, &[2, 3]);
    let sd = g.node("Sqrt", &[&var], vec![]);
    let sd = g.add_scalar(&sd, 1e-3);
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
            let diff = (got - want)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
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
}
