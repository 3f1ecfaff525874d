//! Nearest-neighbour x2 upsampling of the feature decoder (exact in both backends).

use candle_core::{Result, Tensor};
use cbem_export::{Attr, GraphBuilder};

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
