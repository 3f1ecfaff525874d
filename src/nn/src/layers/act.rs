//! LeakyReLU after a layer, in both backends.

use crate::layers::emit::Emit;
use crate::layers::emit::EmitResult;
use crate::ops;
use candle_core::{Module, Result, Tensor};
use cbem_export::GraphBuilder;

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

impl<L: Emit> Emit for Act<L> {
    fn emit(&self, g: &mut GraphBuilder, x: &str) -> EmitResult {
        let y = self.inner.emit(g, x)?;
        Ok(g.leaky_relu(&y, self.alpha))
    }
}
