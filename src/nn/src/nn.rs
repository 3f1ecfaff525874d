//! Layers with one definition for both backends: each struct runs its candle forward and emits the
//! equivalent ONNX nodes, with initializers named by the layer's VarBuilder path.

use crate::ops;
use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use cbem_export::{Attr, GraphBuilder};

/// Result of an ONNX emission.
pub type EmitResult = cbem_export::Result<String>;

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

/// Convolution followed by LeakyReLU: the model's basic block, 2-D or 3-D.
#[derive(Debug, Clone)]
pub struct Act<L> {
    inner: L,
    alpha: f32,
}

/// Wraps a layer with the model's LeakyReLU.
pub fn act<L>(inner: L) -> Act<L> {
    Act {
        inner,
        alpha: crate::config::ModelConfig::LEAKY,
    }
}

impl<L: Module> Module for Act<L> {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        ops::leaky(&self.inner.forward(x)?, self.alpha)
    }
}

/// Layers that can emit themselves into an ONNX graph.
pub trait Emit {
    /// Emits the layer applied to value `x`; returns the output value name.
    fn emit(&self, g: &mut GraphBuilder, x: &str) -> EmitResult;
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

impl<L: Emit> Emit for Act<L> {
    fn emit(&self, g: &mut GraphBuilder, x: &str) -> EmitResult {
        let y = self.inner.emit(g, x)?;
        Ok(g.leaky_relu(&y, self.alpha))
    }
}

/// Nearest-neighbour x2 upsampling (exact in both backends for an integer factor).
pub fn upsample2(x: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    x.upsample_nearest2d(2 * h, 2 * w)
}

/// ONNX emission of [`upsample2`].
pub fn emit_upsample2(g: &mut GraphBuilder, x: &str) -> String {
    let scales = g.const_f32(&[4], &[1.0, 1.0, 2.0, 2.0]);
    g.node(
        "Resize",
        &[x, "", &scales],
        vec![
            Attr::Str("mode", "nearest".into()),
            Attr::Str("coordinate_transformation_mode", "asymmetric".into()),
            Attr::Str("nearest_mode", "floor".into()),
        ],
    )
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

/// The CFNet-style hourglass, 2-D or 3-D: two stride-2 stages down, two transposed convolutions
/// back up with 1x1 skips, LeakyReLU after each sum. One definition serves the cascade's 3-D
/// aggregation and CBEM's 2-D network. Sizes must be divisible by 4 (callers pad).
#[derive(Debug, Clone)]
pub struct Hourglass<C, U> {
    down1: Act<C>,
    conv2: Act<C>,
    down3: Act<C>,
    conv4: Act<C>,
    up5: U,
    redir2: C,
    up6: U,
    redir1: C,
    alpha: f32,
}

/// The 3-D hourglass of the cascade's refinement stages.
pub type Hourglass3d = Hourglass<Conv3d, ConvTranspose3d>;
/// The 2-D hourglass of CBEM.
pub type Hourglass2d = Hourglass<Conv2d, ConvTranspose2d>;

/// Builds a 3-D hourglass of width `c` under `vb`.
pub fn hourglass3d(vb: VarBuilder, c: usize) -> Result<Hourglass3d> {
    Ok(Hourglass {
        down1: act(conv3d_strided(vb.pp("down1"), c, 2 * c, 3, 2)?),
        conv2: act(conv3d(vb.pp("conv2"), 2 * c, 2 * c, 3)?),
        down3: act(conv3d_strided(vb.pp("down3"), 2 * c, 4 * c, 3, 2)?),
        conv4: act(conv3d(vb.pp("conv4"), 4 * c, 4 * c, 3)?),
        up5: conv_transpose3d(vb.pp("up5"), 4 * c, 2 * c)?,
        redir2: conv3d(vb.pp("redir2"), 2 * c, 2 * c, 1)?,
        up6: conv_transpose3d(vb.pp("up6"), 2 * c, c)?,
        redir1: conv3d(vb.pp("redir1"), c, c, 1)?,
        alpha: crate::config::ModelConfig::LEAKY,
    })
}

/// Builds a 2-D hourglass of width `c` under `vb`.
pub fn hourglass2d(vb: VarBuilder, c: usize) -> Result<Hourglass2d> {
    Ok(Hourglass {
        down1: act(conv2d(vb.pp("down1"), c, 2 * c, 3, 2)?),
        conv2: act(conv2d(vb.pp("conv2"), 2 * c, 2 * c, 3, 1)?),
        down3: act(conv2d(vb.pp("down3"), 2 * c, 4 * c, 3, 2)?),
        conv4: act(conv2d(vb.pp("conv4"), 4 * c, 4 * c, 3, 1)?),
        up5: conv_transpose2d(vb.pp("up5"), 4 * c, 2 * c)?,
        redir2: conv2d(vb.pp("redir2"), 2 * c, 2 * c, 1, 1)?,
        up6: conv_transpose2d(vb.pp("up6"), 2 * c, c)?,
        redir1: conv2d(vb.pp("redir1"), c, c, 1, 1)?,
        alpha: crate::config::ModelConfig::LEAKY,
    })
}

impl<C: Module + Emit, U: Module + Emit> Module for Hourglass<C, U> {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let c2 = self.conv2.forward(&self.down1.forward(x)?)?;
        let c4 = self.conv4.forward(&self.down3.forward(&c2)?)?;
        let c5 = ops::leaky(
            &(self.up5.forward(&c4)? + self.redir2.forward(&c2)?)?,
            self.alpha,
        )?;
        ops::leaky(
            &(self.up6.forward(&c5)? + self.redir1.forward(x)?)?,
            self.alpha,
        )
    }
}

impl<C: Module + Emit, U: Module + Emit> Emit for Hourglass<C, U> {
    fn emit(&self, g: &mut GraphBuilder, x: &str) -> EmitResult {
        let t = self.down1.emit(g, x)?;
        let c2 = self.conv2.emit(g, &t)?;
        let t = self.down3.emit(g, &c2)?;
        let c4 = self.conv4.emit(g, &t)?;
        let u5 = self.up5.emit(g, &c4)?;
        let r2 = self.redir2.emit(g, &c2)?;
        let s5 = g.add(&u5, &r2);
        let c5 = g.leaky_relu(&s5, self.alpha);
        let u6 = self.up6.emit(g, &c5)?;
        let r1 = self.redir1.emit(g, x)?;
        let s6 = g.add(&u6, &r1);
        Ok(g.leaky_relu(&s6, self.alpha))
    }
}
