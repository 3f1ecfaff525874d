//! Fast CPU convolutions for candle 0.11.1 (f32, and f64 for gradient checks).
//!
//! candle's own `conv2d` is several times slower than PyTorch on CPU and it has no 3-D
//! convolution at all. These ops run packed im2col over cache-sized tiles of output rows into
//! the `gemm` crate on the rayon pool, and carry their own backward passes (data gradient =
//! GEMM + col2im, weight gradient = GEMM against im2col), so they are drop-in differentiable
//! building blocks for candle's autograd. Inputs that are not contiguous are copied first.
//! Only the CPU device is implemented (2-D ops fall back to candle on other devices).

#![warn(missing_docs)]

mod ops;
mod pointwise;

pub use pointwise::{mse_loss, relu};

use candle_core::{bail, Result, Tensor};
use ops::ConvCfg;

/// Parameters of a 2-D convolution (`[h, w]` order; dilation is always 1).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2dParams {
    /// Stride per spatial axis.
    pub stride: [usize; 2],
    /// Zero padding on both sides of each spatial axis.
    pub padding: [usize; 2],
    /// Channel groups; `groups == cin` is a depthwise convolution.
    pub groups: usize,
}

impl Default for Conv2dParams {
    fn default() -> Self {
        Self {
            stride: [1; 2],
            padding: [0; 2],
            groups: 1,
        }
    }
}

impl Conv2dParams {
    /// Same stride and padding on both axes, one group.
    pub fn new(stride: usize, padding: usize) -> Self {
        Self {
            stride: [stride; 2],
            padding: [padding; 2],
            groups: 1,
        }
    }
    /// These parameters with `groups` channel groups.
    pub fn with_groups(self, groups: usize) -> Self {
        Self { groups, ..self }
    }
}

/// Parameters of a 3-D convolution (`[d, h, w]` order; dilation is always 1).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv3dParams {
    /// Stride per spatial axis.
    pub stride: [usize; 3],
    /// Zero padding on both sides of each spatial axis.
    pub padding: [usize; 3],
    /// Channel groups.
    pub groups: usize,
}

impl Default for Conv3dParams {
    fn default() -> Self {
        Self {
            stride: [1; 3],
            padding: [0; 3],
            groups: 1,
        }
    }
}

impl Conv3dParams {
    /// Same stride and padding on all axes, one group.
    pub fn new(stride: usize, padding: usize) -> Self {
        Self {
            stride: [stride; 3],
            padding: [padding; 3],
            groups: 1,
        }
    }
    /// These parameters with `groups` channel groups.
    pub fn with_groups(self, groups: usize) -> Self {
        Self { groups, ..self }
    }
}

/// Parameters of a 2-D transposed convolution (PyTorch semantics, dilation 1).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvTranspose2dParams {
    /// Stride per spatial axis.
    pub stride: [usize; 2],
    /// Padding removed from both sides of the full output.
    pub padding: [usize; 2],
    /// Extra output rows/columns at the end (must be below the stride).
    pub output_padding: [usize; 2],
    /// Channel groups.
    pub groups: usize,
}

impl Default for ConvTranspose2dParams {
    fn default() -> Self {
        Self {
            stride: [1; 2],
            padding: [0; 2],
            output_padding: [0; 2],
            groups: 1,
        }
    }
}

impl ConvTranspose2dParams {
    /// Same stride, padding and output padding on both axes, one group.
    pub fn new(stride: usize, padding: usize, output_padding: usize) -> Self {
        Self {
            stride: [stride; 2],
            padding: [padding; 2],
            output_padding: [output_padding; 2],
            groups: 1,
        }
    }
}

/// Parameters of a 3-D transposed convolution (PyTorch semantics, dilation 1).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvTranspose3dParams {
    /// Stride per spatial axis.
    pub stride: [usize; 3],
    /// Padding removed from both sides of the full output.
    pub padding: [usize; 3],
    /// Extra output planes/rows/columns at the end (must be below the stride).
    pub output_padding: [usize; 3],
    /// Channel groups.
    pub groups: usize,
}

impl Default for ConvTranspose3dParams {
    fn default() -> Self {
        Self {
            stride: [1; 3],
            padding: [0; 3],
            output_padding: [0; 3],
            groups: 1,
        }
    }
}

impl ConvTranspose3dParams {
    /// Same stride, padding and output padding on all axes, one group.
    pub fn new(stride: usize, padding: usize, output_padding: usize) -> Self {
        Self {
            stride: [stride; 3],
            padding: [padding; 3],
            output_padding: [output_padding; 3],
            groups: 1,
        }
    }
    /// The hourglass upsampling: kernel 3, stride 2, padding 1, output padding 1 (out = 2*in).
    pub fn upsample2x() -> Self {
        Self::new(2, 1, 1)
    }
}

fn check_rank(t: &Tensor, rank: usize, what: &str) -> Result<()> {
    if t.rank() != rank {
        bail!(
            "cbem-kernels: {what} must have rank {rank}, got shape {:?}",
            t.shape()
        )
    }
    Ok(())
}

/// 2-D convolution of NCHW `x` with weight `[cout, cin / groups, kh, kw]` and optional bias
/// `[cout]`; differentiable in all three arguments.
pub fn conv2d(x: &Tensor, w: &Tensor, b: Option<&Tensor>, p: Conv2dParams) -> Result<Tensor> {
    check_rank(x, 4, "conv2d input")?;
    check_rank(w, 4, "conv2d weight")?;
    if !x.device().is_cpu() {
        return candle_conv2d(x, w, b, p);
    }
    ops::fwd_t(cfg2(p), x, w, b)
}

/// [`conv2d`] followed by a ReLU, as one differentiable op (CPU only). Cheaper than
/// `relu(conv2d(..))` in training because candle keeps one gradient buffer per graph node.
pub fn conv2d_relu(x: &Tensor, w: &Tensor, b: Option<&Tensor>, p: Conv2dParams) -> Result<Tensor> {
    check_rank(x, 4, "conv2d input")?;
    check_rank(w, 4, "conv2d weight")?;
    ops::fwd_act(cfg2(p), x, w, b, true)
}

/// [`conv3d`] followed by a ReLU, as one differentiable op (CPU only).
pub fn conv3d_relu(x: &Tensor, w: &Tensor, b: Option<&Tensor>, p: Conv3dParams) -> Result<Tensor> {
    check_rank(x, 5, "conv3d input")?;
    check_rank(w, 5, "conv3d weight")?;
    let cfg = ConvCfg {
        s: p.stride,
        p: p.padding,
        groups: p.groups,
        rank: 5,
    };
    ops::fwd_act(cfg, x, w, b, true)
}

fn cfg2(p: Conv2dParams) -> ConvCfg {
    ConvCfg {
        s: [1, p.stride[0], p.stride[1]],
        p: [0, p.padding[0], p.padding[1]],
        groups: p.groups,
        rank: 4,
    }
}

/// candle's own path for devices these kernels do not cover.
fn candle_conv2d(x: &Tensor, w: &Tensor, b: Option<&Tensor>, p: Conv2dParams) -> Result<Tensor> {
    if p.stride[0] != p.stride[1] || p.padding[0] != p.padding[1] {
        bail!("cbem-kernels: non-CPU conv2d needs equal strides and paddings")
    }
    let y = x.conv2d(w, p.padding[0], p.stride[0], 1, p.groups)?;
    match b {
        Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?),
        None => Ok(y),
    }
}

/// 3-D convolution of NCDHW `x` with weight `[cout, cin / groups, kd, kh, kw]` and optional
/// bias `[cout]`; differentiable in all three arguments. CPU only.
pub fn conv3d(x: &Tensor, w: &Tensor, b: Option<&Tensor>, p: Conv3dParams) -> Result<Tensor> {
    check_rank(x, 5, "conv3d input")?;
    check_rank(w, 5, "conv3d weight")?;
    let cfg = ConvCfg {
        s: p.stride,
        p: p.padding,
        groups: p.groups,
        rank: 5,
    };
    ops::fwd_t(cfg, x, w, b)
}

/// Output size of a transposed convolution along one axis.
fn transposed_size(i: usize, k: usize, s: usize, p: usize, op: usize) -> Result<usize> {
    if op >= s.max(1) {
        bail!("cbem-kernels: output_padding {op} must be smaller than stride {s}")
    }
    let full = (i.max(1) - 1) * s + k + op;
    if i == 0 || full < 2 * p + 1 {
        bail!("cbem-kernels: transposed convolution output would be empty")
    }
    Ok(full - 2 * p)
}

/// 2-D transposed convolution (PyTorch `conv_transpose2d`): NCHW `x`, weight
/// `[cin, cout / groups, kh, kw]`, optional bias `[cout]`; differentiable.
pub fn conv_transpose2d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    p: ConvTranspose2dParams,
) -> Result<Tensor> {
    check_rank(x, 4, "conv_transpose2d input")?;
    check_rank(w, 4, "conv_transpose2d weight")?;
    let (_, _, h, wd) = x.dims4()?;
    let (_, _, kh, kw) = w.dims4()?;
    let out = [
        1,
        transposed_size(h, kh, p.stride[0], p.padding[0], p.output_padding[0])?,
        transposed_size(wd, kw, p.stride[1], p.padding[1], p.output_padding[1])?,
    ];
    let cfg = ConvCfg {
        s: [1, p.stride[0], p.stride[1]],
        p: [0, p.padding[0], p.padding[1]],
        groups: p.groups,
        rank: 4,
    };
    ops::data_t(cfg, out, x, w, b)
}

/// 3-D transposed convolution (PyTorch/ONNX `ConvTranspose`): NCDHW `x`, weight
/// `[cin, cout / groups, kd, kh, kw]`, optional bias `[cout]`; differentiable. CPU only.
pub fn conv_transpose3d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    p: ConvTranspose3dParams,
) -> Result<Tensor> {
    check_rank(x, 5, "conv_transpose3d input")?;
    check_rank(w, 5, "conv_transpose3d weight")?;
    let (_, _, d, h, wd) = x.dims5()?;
    let (_, _, kd, kh, kw) = w.dims5()?;
    let i = [d, h, wd];
    let k = [kd, kh, kw];
    let mut out = [0; 3];
    for a in 0..3 {
        out[a] = transposed_size(i[a], k[a], p.stride[a], p.padding[a], p.output_padding[a])?;
    }
    let cfg = ConvCfg {
        s: p.stride,
        p: p.padding,
        groups: p.groups,
        rank: 5,
    };
    ops::data_t(cfg, out, x, w, b)
}

/// Floating-point operations (multiply + add) of a forward convolution with these NCDHW
/// input, weight and output shapes, for GFLOP/s figures.
pub fn conv_flops(x_dims: &[usize], w_dims: &[usize], y_dims: &[usize]) -> f64 {
    let n = x_dims[0] as f64;
    let per_out: f64 = w_dims[1..].iter().product::<usize>() as f64;
    let outs: f64 = y_dims[1..].iter().product::<usize>() as f64;
    2.0 * n * outs * per_out
}
