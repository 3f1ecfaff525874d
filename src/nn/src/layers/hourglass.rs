//! The CFNet-style hourglass, 2-D (CBEM) and 3-D (cost aggregation), from one definition.

use crate::layers::act::act;
use crate::layers::act::Act;
use crate::layers::conv::conv3d_strided;
use crate::layers::conv::conv_transpose2d;
use crate::layers::conv::Conv2d;
use crate::layers::conv::Conv3d;
use crate::layers::conv::ConvTranspose2d;
use crate::layers::conv::ConvTranspose3d;
use crate::layers::conv::{conv2d, conv3d, conv_transpose3d};
use crate::layers::emit::Emit;
use crate::layers::emit::EmitResult;
use crate::ops;
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use cbem_export::GraphBuilder;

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
