//! Differentiable tensor operations the model and the losses need beyond candle's own, each next
//! to the ONNX emission that computes the same thing (where the op appears in an exported graph).
//! candle 0.11 has no conv3d and no backward for bilinear upsampling (docs/DESIGN.md §7); the
//! versions here are built from ops that do have a backward.

mod conv;
mod hypotheses;
mod norm;
mod regress;
mod resize;
mod volume;
mod warp;

#[cfg(test)]
mod tests;

pub use conv::{candle_convs, conv2d, conv3d, conv3d_stacked, conv_transpose3d};
pub use hypotheses::{emit_refine_hypotheses, refine_hypotheses};
pub use norm::{
    emit_l2_normalize, emit_standardize, emit_standardize_with, l2_normalize, leaky, standardize,
    standardize_with,
};
pub use regress::{emit_soft_argmin, emit_soft_argmin_pixel, soft_argmin, soft_argmin_pixel};
pub use resize::{
    emit_crop_like, emit_pad_to_multiple, emit_upsample_bilinear, pad_to_multiple,
    upsample_bilinear,
};
pub use volume::{
    emit_group_corr, emit_group_corr5, emit_shift_x, group_corr, group_corr5, shift_x,
};
pub use warp::{
    emit_warp_features, emit_warp_gather, emit_warp_taps, flip_x, warp_features, warp_x, WarpTaps,
};
