//! Layers with one definition for both backends: each struct runs its candle forward and emits
//! the equivalent ONNX nodes, with initializers named by the layer's VarBuilder path
//! (docs/DESIGN.md §9, "One definition per layer").

mod act;
mod conv;
mod emit;
mod hourglass;
mod resize;

pub use act::{act, Act};
pub use conv::{
    conv2d, conv2d_zero, conv3d, conv3d_strided, conv_transpose2d, conv_transpose3d, Conv2d,
    Conv3d, ConvTranspose2d, ConvTranspose3d,
};
pub use emit::{Emit, EmitResult};
pub use hourglass::{hourglass2d, hourglass3d, Hourglass, Hourglass2d, Hourglass3d};
pub use resize::{emit_upsample2, upsample2};
