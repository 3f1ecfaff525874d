//! The one interface through which a layer writes itself into an ONNX graph.

use cbem_export::GraphBuilder;

/// Result of an ONNX emission.
pub type EmitResult = cbem_export::Result<String>;

/// Layers that can emit themselves into an ONNX graph.
pub trait Emit {
    /// Emits the layer applied to value `x`; returns the output value name.
    fn emit(&self, g: &mut GraphBuilder, x: &str) -> EmitResult;
}
