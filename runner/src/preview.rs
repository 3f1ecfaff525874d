//! Colour previews of disparity maps.

use crate::error::Result;
use cbem::data::raster::{colorize, write_png_rgb, Plane};
use std::path::Path;

/// Height of the legend strip for an image of `height` rows: visible on small tiles, not dominant on
/// large ones.
fn legend_height(height: usize) -> usize {
    (height / 16).clamp(6, 48)
}

/// Renders `disp` with the shared colour map over [vmin, vmax] and appends a legend strip below it:
/// a left-to-right ramp from vmin to vmax (same colour map, so the two can be compared by eye) with
/// a white tick where the disparity is zero, which matters for signed satellite disparities.
pub fn render(disp: &Plane, vmin: f32, vmax: f32) -> (usize, usize, Vec<u8>) {
    let (w, h) = (disp.width, disp.height);
    let mut rgb = colorize(disp, vmin, vmax);
    let gap = 2;
    let lh = legend_height(h);
    rgb.extend(std::iter::repeat_n(0u8, gap * w * 3));
    let span = (vmax - vmin).max(f32::EPSILON);
    let ramp: Vec<f32> = (0..w)
        .map(|x| vmin + span * (x as f32 + 0.5) / w.max(1) as f32)
        .collect();
    let row = Plane {
        width: w,
        height: 1,
        data: ramp,
    };
    let mut row_rgb = colorize(&row, vmin, vmax);
    if vmin < 0.0 && vmax > 0.0 && w > 0 {
        let zero = ((-vmin / span) * w as f32).floor() as usize;
        let zero = zero.min(w - 1);
        row_rgb[zero * 3..zero * 3 + 3].copy_from_slice(&[255, 255, 255]);
    }
    for _ in 0..lh {
        rgb.extend_from_slice(&row_rgb);
    }
    (w, h + gap + lh, rgb)
}

/// Writes the preview PNG (atomically, through `cbem`'s writer).
pub fn write(path: &Path, disp: &Plane, vmin: f32, vmax: f32) -> Result<()> {
    let (w, h, rgb) = render(disp, vmin, vmax);
    write_png_rgb(path, w, h, &rgb)?;
    Ok(())
}
