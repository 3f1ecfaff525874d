//! Visualisation: the turbo colour map for disparity previews and grey previews of [0, 1] planes.

use crate::contract::INVALID_DISP;
use crate::error::Result;
use crate::io::png::encode_png;
use crate::plane::Plane;
use crate::raster::check_len;
use std::path::Path;

/// Writes a plane of values in [0, 1] as an 8-bit grey PNG (clamped; non-finite as black).
pub fn write_gray_png(path: &Path, plane: &Plane) -> Result<()> {
    check_len(path, plane.data.len(), plane.width, plane.height, 1)?;
    let bytes: Vec<u8> = plane.data.iter().map(|&v| unit_to_u8(v)).collect();
    encode_png(
        path,
        plane.width,
        plane.height,
        &bytes,
        image::ExtendedColorType::L8,
    )
}

fn unit_to_u8(v: f32) -> u8 {
    if v.is_finite() {
        (v.clamp(0.0, 1.0) * 255.0).round() as u8
    } else {
        0
    }
}

/// Turbo colour map (Google's polynomial approximation): perceptually ordered, readable for
/// signed disparity once `vmin..vmax` spans the range.
pub fn turbo(t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0) as f64;
    let r = 0.13572138
        + t * (4.61539260
            + t * (-42.66032258 + t * (132.13108234 + t * (-152.94239396 + t * 59.28637943))));
    let g = 0.09140261
        + t * (2.19418839
            + t * (4.84296658 + t * (-14.18503333 + t * (4.27729857 + t * 2.82956604))));
    let b = 0.10667330
        + t * (12.64194608
            + t * (-60.58204836 + t * (110.36276771 + t * (-89.90310912 + t * 27.34824973))));
    let c = |v: f64| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    [c(r), c(g), c(b)]
}

/// Colourises a plane with the turbo map over [vmin, vmax]; -999 and non-finite pixels are black.
pub fn colorize(plane: &Plane, vmin: f32, vmax: f32) -> Vec<u8> {
    let span = if vmax > vmin { vmax - vmin } else { 1.0 };
    let mut out = Vec::with_capacity(plane.data.len() * 3);
    for &v in &plane.data {
        if !v.is_finite() || v == INVALID_DISP {
            out.extend_from_slice(&[0, 0, 0]);
        } else {
            out.extend_from_slice(&turbo((v - vmin) / span));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::Error;
    use crate::io::png::write_png_rgb;
    use crate::io::read::read_raster;

    #[test]
    fn colour_map_and_png() {
        let p = Plane::new(4, 1, vec![-10.0, 10.0, -999.0, f32::NAN]);
        let c = colorize(&p, -10.0, 10.0);
        assert_eq!(c.len(), 12);
        assert_eq!(&c[6..12], &[0, 0, 0, 0, 0, 0]);
        assert_eq!(&c[0..3], &turbo(0.0));
        assert_eq!(&c[3..6], &turbo(1.0));
        // Turbo runs dark blue -> red; the middle is bright.
        let (lo, mid, hi) = (turbo(0.1), turbo(0.5), turbo(1.0));
        assert!(lo[2] > lo[0] && hi[0] > hi[2], "{lo:?} {hi:?}");
        let lum = |c: [u8; 3]| c.iter().map(|&v| v as u32).sum::<u32>();
        assert!(lum(mid) > lum(lo) && lum(mid) > lum(hi));
        let t = tempfile::tempdir().unwrap();
        let q = t.path().join("c.png");
        write_png_rgb(&q, 4, 1, &c).unwrap();
        assert_eq!(
            read_raster(&q).unwrap().data,
            c.iter().map(|&v| v as f32).collect::<Vec<_>>()
        );
        assert!(write_png_rgb(&q, 5, 1, &c).is_err());
        // Output into a missing folder is an I/O error naming it.
        assert!(matches!(
            write_png_rgb(&t.path().join("no/c.png"), 4, 1, &c),
            Err(Error::Io { .. })
        ));
    }
}
