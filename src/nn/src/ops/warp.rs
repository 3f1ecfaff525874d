//! Warping along x by a per-pixel disparity, with linear interpolation so that the range
//! scalars of the refinement stages get gradients (docs/DESIGN.md §3), and mirroring.

use candle_core::{DType, Result, Tensor, D};
use cbem_export::{Attr, GraphBuilder};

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

/// ONNX emission of [`warp_features`]: [`emit_warp_taps`] then [`emit_warp_gather`]. `channels`
/// and `hyps` are the static C and D.
pub fn emit_warp_features(
    g: &mut GraphBuilder,
    f: &str,
    disp: &str,
    channels: usize,
    hyps: usize,
) -> String {
    let taps = emit_warp_taps(g, f, disp, hyps);
    emit_warp_gather(g, f, &taps, channels)
}

/// The two linear-interpolation taps of a warp by float hypotheses, shared by every tensor warped
/// with the same hypotheses: flat int64 indices into the source's pixels (one index per output
/// sample, never expanded over channels) and their weights [N, D, H, W, 1], zero where a tap
/// falls outside the image.
#[derive(Debug, Clone)]
pub struct WarpTaps {
    idx: [String; 2],
    weight: [String; 2],
    /// [N, D, H, W] as an int64 shape tensor, the output's shape but for the channels.
    nhw: String,
}

/// Emits the taps of [`warp_features`] for hypotheses `disp` [N, D, H, W] over sources shaped
/// like `like` [N, C, H, W]: Floor, Min/Max clamping and validity exactly as the candle forward,
/// then flat indices (n H + y) W + x computed in int64 so that no size loses precision.
pub fn emit_warp_taps(g: &mut GraphBuilder, like: &str, disp: &str, hyps: usize) -> WarpTaps {
    let shape = g.node("Shape", &[like], vec![]);
    let n_i = g.slice(&shape, &[0], &[1], &[0]);
    let h_i = g.slice(&shape, &[2], &[3], &[0]);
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
    let w0 = g.unsqueeze(&w0, &[4]);
    let w1 = g.unsqueeze(&w1, &[4]);
    // row offsets (n H + y) W as int64 [N, 1, H, 1]
    let zero_i = g.const_i64(&[0]);
    let one_i = g.const_i64(&[1]);
    let range = |g: &mut GraphBuilder, n: &str| {
        let z = g.squeeze(&zero_i, &[0]);
        let o = g.squeeze(&one_i, &[0]);
        let n = g.squeeze(n, &[0]);
        g.node("Range", &[&z, &n, &o], vec![])
    };
    let ns = range(g, &n_i);
    let ys = range(g, &h_i);
    let ns = g.unsqueeze(&ns, &[1, 2, 3]);
    let ys = g.unsqueeze(&ys, &[0, 1, 3]);
    let nh = g.mul(&ns, &h_i);
    let rows = g.add(&nh, &ys);
    let off = g.mul(&rows, &w_i);
    let flat = |g: &mut GraphBuilder, x: &str| {
        let i = g.node("Cast", &[x], vec![Attr::Int("to", 7)]);
        let i = g.add(&i, &off);
        let all = g.const_i64(&[-1]);
        g.node("Reshape", &[&i, &all], vec![])
    };
    let idx = [flat(g, &x0c), flat(g, &x1c)];
    let dn = g.const_i64(&[hyps as i64]);
    let hw = g.slice(&shape, &[2], &[4], &[0]);
    let nhw = g.concat(&[&n_i, &dn, &hw], 0);
    WarpTaps {
        idx,
        weight: [w0, w1],
        nhw,
    }
}

/// Warps `f` [N, C, H, W] (C = `channels`, static) with `taps`. The source is made channels-last,
/// [N*H*W, C], so that each Gather index copies a run of C floats instead of one (onnxruntime's
/// Gather costs per index); the two taps are weighted and summed in that layout and one Transpose
/// brings the sum to [N, C, D, H, W] (docs/DESIGN.md §7, the warp as Gather).
pub fn emit_warp_gather(g: &mut GraphBuilder, f: &str, taps: &WarpTaps, channels: usize) -> String {
    let nhwc = g.node(
        "Transpose",
        &[f],
        vec![Attr::Ints("perm", vec![0, 2, 3, 1])],
    );
    let rows_c = g.const_i64(&[-1, channels as i64]);
    let fl = g.node("Reshape", &[&nhwc, &rows_c], vec![]);
    let c1 = g.const_i64(&[channels as i64]);
    let out_shape = g.concat(&[&taps.nhw, &c1], 0);
    let mut parts = Vec::new();
    for (idx, w) in taps.idx.iter().zip(&taps.weight) {
        let s = g.node("Gather", &[&fl, idx], vec![Attr::Int("axis", 0)]);
        let s = g.node("Reshape", &[&s, &out_shape], vec![]);
        parts.push(g.mul(&s, w));
    }
    let sum = g.add(&parts[0], &parts[1]);
    g.node(
        "Transpose",
        &[&sum],
        vec![Attr::Ints("perm", vec![0, 4, 1, 2, 3])],
    )
}
