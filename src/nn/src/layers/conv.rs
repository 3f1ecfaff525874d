//! Convolution layers (2-D, 3-D, transposed) with bias: candle forward and ONNX emission side by
//! side, initializers named by the layer's VarBuilder path.

use crate::layers::emit::Emit;
use crate::layers::emit::EmitResult;
use crate::ops;
use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use cbem_export::{Attr, GraphBuilder};

const KAIMING: Init = candle_nn::init::DEFAULT_KAIMING_NORMAL;

/// A 2-D convolution with bias; "same" padding for odd kernels.
#[derive(Debug, Clone)]
pub struct Conv2d {
    w: Tensor,
    b: Tensor,
    stride: usize,
    pad: usize,
    path: String,
}

/// Builds a [`Conv2d`] under the VarBuilder path `vb`.
pub fn conv2d(vb: VarBuilder, cin: usize, cout: usize, k: usize, stride: usize) -> Result<Conv2d> {
    let w = vb.get_with_hints((cout, cin, k, k), "weight", KAIMING)?;
    let b = vb.get_with_hints(cout, "bias", Init::Const(0.0))?;
    Ok(Conv2d {
        w,
        b,
        stride,
        pad: k / 2,
        path: vb.prefix(),
    })
}

/// Builds a [`Conv2d`] (stride 1) whose weights start at zero: the head of a residual branch that
/// must leave its input unchanged until trained.
pub fn conv2d_zero(vb: VarBuilder, cin: usize, cout: usize, k: usize) -> Result<Conv2d> {
    let w = vb.get_with_hints((cout, cin, k, k), "weight", Init::Const(0.0))?;
    let b = vb.get_with_hints(cout, "bias", Init::Const(0.0))?;
    Ok(Conv2d {
        w,
        b,
        stride: 1,
        pad: k / 2,
        path: vb.prefix(),
    })
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        ops::conv2d(x, &self.w, Some(&self.b), self.stride, self.pad)
    }
}

impl Conv2d {
    /// Emits an ONNX Conv node.
    pub fn emit(&self, g: &mut GraphBuilder, x: &str) -> EmitResult {
        let w = g.weight_tensor(&format!("{}.weight", self.path), &self.w)?;
        let b = g.weight_tensor(&format!("{}.bias", self.path), &self.b)?;
        let k = self.w.dim(2)? as i64;
        let p = self.pad as i64;
        let s = self.stride as i64;
        Ok(g.node(
            "Conv",
            &[x, &w, &b],
            vec![
                Attr::Ints("kernel_shape", vec![k, k]),
                Attr::Ints("pads", vec![p, p, p, p]),
                Attr::Ints("strides", vec![s, s]),
            ],
        ))
    }
}

/// A 3-D convolution with bias, "same" padding (kernel 3 or 1), stride 1 or 2.
#[derive(Debug, Clone)]
pub struct Conv3d {
    w: Tensor,
    b: Tensor,
    pad: usize,
    stride: usize,
    path: String,
}

/// Builds a stride-1 [`Conv3d`] under the VarBuilder path `vb`.
pub fn conv3d(vb: VarBuilder, cin: usize, cout: usize, k: usize) -> Result<Conv3d> {
    conv3d_strided(vb, cin, cout, k, 1)
}

/// Builds a [`Conv3d`] with a stride (2 halves D, H and W, the hourglass's way down).
pub fn conv3d_strided(
    vb: VarBuilder,
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
) -> Result<Conv3d> {
    let w = vb.get_with_hints((cout, cin, k, k, k), "weight", KAIMING)?;
    let b = vb.get_with_hints(cout, "bias", Init::Const(0.0))?;
    Ok(Conv3d {
        w,
        b,
        pad: k / 2,
        stride,
        path: vb.prefix(),
    })
}

impl Module for Conv3d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        ops::conv3d(x, &self.w, Some(&self.b), self.stride, self.pad)
    }
}

/// A 3x3x3 transposed 3-D convolution with bias that doubles D, H and W (stride 2, padding 1,
/// output padding 1): the hourglass's way up.
#[derive(Debug, Clone)]
pub struct ConvTranspose3d {
    w: Tensor,
    b: Tensor,
    path: String,
}

/// Builds a [`ConvTranspose3d`] under `vb`; the weight is [cin, cout, 3, 3, 3] (PyTorch/ONNX).
pub fn conv_transpose3d(vb: VarBuilder, cin: usize, cout: usize) -> Result<ConvTranspose3d> {
    let w = vb.get_with_hints((cin, cout, 3, 3, 3), "weight", KAIMING)?;
    let b = vb.get_with_hints(cout, "bias", Init::Const(0.0))?;
    Ok(ConvTranspose3d {
        w,
        b,
        path: vb.prefix(),
    })
}

impl Module for ConvTranspose3d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        ops::conv_transpose3d(x, &self.w, Some(&self.b), 2, 1, 1)
    }
}

impl Emit for ConvTranspose3d {
    fn emit(&self, g: &mut GraphBuilder, x: &str) -> EmitResult {
        let w = g.weight_tensor(&format!("{}.weight", self.path), &self.w)?;
        let b = g.weight_tensor(&format!("{}.bias", self.path), &self.b)?;
        Ok(g.node(
            "ConvTranspose",
            &[x, &w, &b],
            vec![
                Attr::Ints("kernel_shape", vec![3, 3, 3]),
                Attr::Ints("pads", vec![1, 1, 1, 1, 1, 1]),
                Attr::Ints("strides", vec![2, 2, 2]),
                Attr::Ints("output_padding", vec![1, 1, 1]),
            ],
        ))
    }
}

impl Conv3d {
    /// Emits a native 5-D ONNX Conv node.
    pub fn emit(&self, g: &mut GraphBuilder, x: &str) -> EmitResult {
        let w = g.weight_tensor(&format!("{}.weight", self.path), &self.w)?;
        let b = g.weight_tensor(&format!("{}.bias", self.path), &self.b)?;
        let k = self.w.dim(2)? as i64;
        let p = self.pad as i64;
        let s = self.stride as i64;
        Ok(g.node(
            "Conv",
            &[x, &w, &b],
            vec![
                Attr::Ints("kernel_shape", vec![k, k, k]),
                Attr::Ints("pads", vec![p, p, p, p, p, p]),
                Attr::Ints("strides", vec![s, s, s]),
            ],
        ))
    }
}

impl Emit for Conv2d {
    fn emit(&self, g: &mut GraphBuilder, x: &str) -> EmitResult {
        Conv2d::emit(self, g, x)
    }
}

impl Emit for Conv3d {
    fn emit(&self, g: &mut GraphBuilder, x: &str) -> EmitResult {
        Conv3d::emit(self, g, x)
    }
}

/// A 3x3 transposed 2-D convolution with bias that doubles H and W (stride 2, padding 1, output
/// padding 1): the way up of CBEM's 2-D hourglasses.
#[derive(Debug, Clone)]
pub struct ConvTranspose2d {
    w: Tensor,
    b: Tensor,
    path: String,
}

/// Builds a [`ConvTranspose2d`] under `vb`; the weight is [cin, cout, 3, 3] (PyTorch/ONNX).
pub fn conv_transpose2d(vb: VarBuilder, cin: usize, cout: usize) -> Result<ConvTranspose2d> {
    let w = vb.get_with_hints((cin, cout, 3, 3), "weight", KAIMING)?;
    let b = vb.get_with_hints(cout, "bias", Init::Const(0.0))?;
    Ok(ConvTranspose2d {
        w,
        b,
        path: vb.prefix(),
    })
}

impl Module for ConvTranspose2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        cbem_kernels::conv_transpose2d(
            x,
            &self.w,
            Some(&self.b),
            cbem_kernels::ConvTranspose2dParams::new(2, 1, 1),
        )
    }
}

impl Emit for ConvTranspose2d {
    fn emit(&self, g: &mut GraphBuilder, x: &str) -> EmitResult {
        let w = g.weight_tensor(&format!("{}.weight", self.path), &self.w)?;
        let b = g.weight_tensor(&format!("{}.bias", self.path), &self.b)?;
        Ok(g.node(
            "ConvTranspose",
            &[x, &w, &b],
            vec![
                Attr::Ints("kernel_shape", vec![3, 3]),
                Attr::Ints("pads", vec![1, 1, 1, 1]),
                Attr::Ints("strides", vec![2, 2]),
                Attr::Ints("output_padding", vec![1, 1]),
            ],
        ))
    }
}
