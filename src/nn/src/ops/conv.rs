//! Convolutions: the project's fast kernels by default, candle's own (with conv3d as stacked
//! depth taps) under `CBEM_CONV=candle`. candle 0.11 has no conv3d (docs/DESIGN.md §7).

use candle_core::{Result, Tensor};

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
/// project's kernels (candle 0.11 has no conv3d; docs/DESIGN.md §7).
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
/// channels (docs/DESIGN.md §7). Exact, but slow; the reference path of `CBEM_CONV=candle`.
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
