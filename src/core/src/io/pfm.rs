//! PFM disparity maps (SceneFlow): single- or three-channel float, rows bottom-to-top.

use crate::error::{Error, Result};
use crate::fsutil::write_atomic;
use crate::plane::Plane;
use crate::raster::check_len;
use std::path::Path;

/// Decodes a PFM; a colour PFM's first channel is the disparity. Rows come back top-to-bottom.
pub(crate) fn decode_pfm(path: &Path, bytes: &[u8]) -> Result<Plane> {
    // Header: "Pf"|"PF", width, height, scale as whitespace-separated tokens, then exactly one
    // whitespace byte before the binary data.
    let mut pos = 0usize;
    let mut tokens = Vec::with_capacity(4);
    while tokens.len() < 4 {
        while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        let start = pos;
        while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        if start == pos || pos - start > 64 {
            return Err(Error::decode(path, "truncated or malformed PFM header"));
        }
        tokens.push(String::from_utf8_lossy(&bytes[start..pos]).into_owned());
    }
    pos += 1; // the single whitespace byte after the scale
    let channels = if tokens[0] == "PF" { 3 } else { 1 };
    let parse = |s: &str| {
        s.parse::<usize>()
            .map_err(|_| Error::decode(path, "bad PFM size"))
    };
    let (w, h) = (parse(&tokens[1])?, parse(&tokens[2])?);
    let scale: f32 = tokens[3]
        .parse()
        .map_err(|_| Error::decode(path, "bad PFM scale"))?;
    if scale == 0.0 || !scale.is_finite() {
        return Err(Error::decode(path, "PFM scale must be a non-zero number"));
    }
    let little = scale < 0.0;
    let need = w
        .checked_mul(h)
        .and_then(|n| n.checked_mul(channels * 4))
        .ok_or_else(|| Error::decode(path, "PFM size overflows"))?;
    if bytes.len() < pos || bytes.len() - pos < need {
        return Err(Error::decode(
            path,
            format!(
                "truncated PFM: {} data bytes, need {need}",
                bytes.len().saturating_sub(pos)
            ),
        ));
    }
    let body = &bytes[pos..pos + need];
    let mut data = vec![0.0f32; w * h];
    for row in 0..h {
        let dst_row = h - 1 - row;
        for x in 0..w {
            let o = ((row * w + x) * channels) * 4;
            let b = [body[o], body[o + 1], body[o + 2], body[o + 3]];
            data[dst_row * w + x] = if little {
                f32::from_le_bytes(b)
            } else {
                f32::from_be_bytes(b)
            };
        }
    }
    Ok(Plane {
        width: w,
        height: h,
        data,
    })
}

/// Writes a single-channel little-endian PFM (rows bottom-to-top, as the format and SceneFlow
/// store them), atomically: the counterpart of [`crate::io::read::read_disparity`] for PFM.
pub fn write_pfm(path: &Path, plane: &Plane) -> Result<()> {
    check_len(path, plane.data.len(), plane.width, plane.height, 1)?;
    let mut bytes = format!("Pf\n{} {}\n-1\n", plane.width, plane.height).into_bytes();
    for row in plane.data.chunks(plane.width).rev() {
        for v in row {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
    }
    write_atomic(path, &bytes)
}
