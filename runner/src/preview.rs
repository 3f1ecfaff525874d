//! Colour previews of disparity maps.

use crate::error::Result;
use cbem_core::io::write_png_rgb;
use cbem_core::plane::Plane;
use cbem_core::viz::colorize;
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

/// Writes the disparity preview and, to its right, the error score over [0, smax] (same colour
/// map, its own legend), so that where the model says it is wrong can be read against the map.
pub fn write_with_score(
    path: &Path,
    disp: &Plane,
    vmin: f32,
    vmax: f32,
    score: &Plane,
    smax: f32,
) -> Result<()> {
    let (w, h, a) = render(disp, vmin, vmax);
    let (ws, hs, b) = render(score, 0.0, smax);
    debug_assert_eq!((w, h), (ws, hs));
    let gap = 4;
    let tw = w + gap + ws;
    let mut rgb = vec![0u8; tw * h * 3];
    for y in 0..h {
        let dst = &mut rgb[y * tw * 3..(y + 1) * tw * 3];
        dst[..w * 3].copy_from_slice(&a[y * w * 3..(y + 1) * w * 3]);
        dst[(w + gap) * 3..].copy_from_slice(&b[y * ws * 3..(y + 1) * ws * 3]);
    }
    write_png_rgb(path, tw, h, &rgb)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn score_preview_sits_right_of_the_disparity() {
        let t = tempfile::tempdir().unwrap();
        let d = Plane::new(8, 6, vec![1.0; 48]);
        let s = Plane::new(8, 6, vec![0.5; 48]);
        let p = t.path().join("p.png");
        write_with_score(&p, &d, -4.0, 4.0, &s, 1.0).unwrap();
        let img = image::open(&p).unwrap();
        let (w1, h1, _) = render(&d, -4.0, 4.0);
        assert_eq!(
            (img.width() as usize, img.height() as usize),
            (2 * w1 + 4, h1)
        );
    }
}
