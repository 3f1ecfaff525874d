//! Round trips and failure modes of the whole-image readers and writers, across formats.

use crate::error::Error;
use crate::io::pfm::write_pfm;
use crate::io::png::write_raster_png;
use crate::io::read::{read_disparity, read_raster};
use crate::io::tiff::geo::GeoTags;
use crate::io::tiff::write::{write_disparity_tiff, write_raster_tiff};
use crate::plane::Plane;
use crate::raster::Raster;
use crate::viz::write_gray_png;
use std::io::Cursor;
use std::path::{Path, PathBuf};
use tiff::decoder::Decoder;
use tiff::encoder::{colortype, Compression, TiffEncoder};
use tiff::tags::Tag;

fn tmp() -> tempfile::TempDir {
    tempfile::tempdir().unwrap()
}

/// A hand-made little-endian TIFF, uncompressed, striped (one strip) or tiled, so that
/// layouts the `tiff` encoder cannot write (tiles, 2 or 5 bands) can be tested.
#[allow(clippy::too_many_arguments)] // mirrors the TIFF tags one to one
fn handmade_tiff(
    w: u32,
    h: u32,
    spp: u16,
    bits: u16,
    fmt: u16,
    photometric: u16,
    tile: Option<u32>,
    sample: impl Fn(u32, u32, u16) -> Vec<u8>,
) -> Vec<u8> {
    let bps = (bits / 8) as usize;
    let mut chunks: Vec<Vec<u8>> = Vec::new();
    match tile {
        None => {
            let mut d = Vec::new();
            for y in 0..h {
                for x in 0..w {
                    for s in 0..spp {
                        d.extend(sample(x, y, s));
                    }
                }
            }
            chunks.push(d);
        }
        Some(t) => {
            for ty in 0..h.div_ceil(t) {
                for tx in 0..w.div_ceil(t) {
                    let mut d = Vec::new();
                    for y in ty * t..(ty + 1) * t {
                        for x in tx * t..(tx + 1) * t {
                            for s in 0..spp {
                                if x < w && y < h {
                                    d.extend(sample(x, y, s));
                                } else {
                                    d.extend(vec![0u8; bps]); // tile padding
                                }
                            }
                        }
                    }
                    chunks.push(d);
                }
            }
        }
    }
    // Entries: (tag, type, values); type 3 = SHORT, 4 = LONG.
    let n_chunks = chunks.len() as u32;
    let mut entries: Vec<(u16, u16, Vec<u32>)> = vec![
        (256, 4, vec![w]),
        (257, 4, vec![h]),
        (258, 3, vec![bits as u32; spp as usize]),
        (259, 3, vec![1]),
        (262, 3, vec![photometric as u32]),
        (277, 3, vec![spp as u32]),
        (339, 3, vec![fmt as u32; spp as usize]),
    ];
    let extra = match photometric {
        2 => spp.saturating_sub(3),
        _ => spp.saturating_sub(1),
    };
    if extra > 0 {
        entries.push((338, 3, vec![0; extra as usize]));
    }
    let (off_tag, cnt_tag) = if let Some(t) = tile {
        entries.push((322, 4, vec![t]));
        entries.push((323, 4, vec![t]));
        (324, 325)
    } else {
        entries.push((278, 4, vec![h]));
        (273, 279)
    };
    entries.push((off_tag, 4, vec![0; n_chunks as usize])); // patched below
    entries.push((cnt_tag, 4, chunks.iter().map(|c| c.len() as u32).collect()));
    entries.sort_by_key(|e| e.0);
    let ifd_len = 2 + 12 * entries.len() + 4;
    let mut extra_area: Vec<u8> = Vec::new();
    let extra_start = 8 + ifd_len;
    let data_len_extra: usize = entries
        .iter()
        .map(|(_, t, v)| {
            let sz = if *t == 3 { 2 } else { 4 } * v.len();
            if sz > 4 {
                sz
            } else {
                0
            }
        })
        .sum();
    let data_start = extra_start + data_len_extra;
    let mut offsets = Vec::new();
    let mut pos = data_start as u32;
    for c in &chunks {
        offsets.push(pos);
        pos += c.len() as u32;
    }
    let mut out = b"II*\0".to_vec();
    out.extend(8u32.to_le_bytes());
    out.extend((entries.len() as u16).to_le_bytes());
    for (tag, ty, vals) in &entries {
        let vals = if *tag == off_tag {
            offsets.clone()
        } else {
            vals.clone()
        };
        out.extend(tag.to_le_bytes());
        out.extend(ty.to_le_bytes());
        out.extend((vals.len() as u32).to_le_bytes());
        let mut bytes = Vec::new();
        for v in &vals {
            if *ty == 3 {
                bytes.extend((*v as u16).to_le_bytes());
            } else {
                bytes.extend(v.to_le_bytes());
            }
        }
        if bytes.len() <= 4 {
            bytes.resize(4, 0);
            out.extend(bytes);
        } else {
            out.extend(((extra_start + extra_area.len()) as u32).to_le_bytes());
            extra_area.extend(bytes);
        }
    }
    out.extend(0u32.to_le_bytes());
    out.extend(extra_area);
    assert_eq!(out.len(), data_start);
    for c in chunks {
        out.extend(c);
    }
    out
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

#[test]
fn disparity_tiff_roundtrip_bit_exact_with_geo() {
    let t = tmp();
    let vals = [
        0.0,
        -0.0,
        1.25,
        -37.5,
        -999.0,
        f32::NAN,
        f32::INFINITY,
        1e-30,
    ];
    let data: Vec<f32> = (0..40 * 30)
        .map(|i| vals[i % vals.len()] + if i % 7 == 0 { i as f32 * 0.01 } else { 0.0 })
        .collect();
    let plane = Plane::new(40, 30, data);
    let geo = GeoTags {
        pixel_scale: Some(vec![0.3, 0.3, 0.0]),
        tiepoint: Some(vec![0.0, 0.0, 0.0, 435000.5, 3350000.25, 0.0]),
        transformation: None,
        key_directory: Some(vec![1, 1, 0, 2, 1024, 0, 1, 1, 3072, 0, 1, 32617]),
        double_params: Some(vec![6378137.0]),
        ascii_params: Some("WGS 84 / UTM zone 17N|".into()),
    };
    let p = t.path().join("d.tif");
    write_disparity_tiff(&p, &plane, Some(&geo)).unwrap();
    let back = read_disparity(&p).unwrap();
    assert_eq!((back.width, back.height), (40, 30));
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&back.data), bits(&plane.data));
    // The GeoTIFF tags come back as written, and the no-data tag says -999.
    let r = read_raster(&p).unwrap();
    assert_eq!(r.bit_depth, 32);
    assert_eq!(r.geo.as_ref(), Some(&geo));
    let bytes = std::fs::read(&p).unwrap();
    let mut dec = Decoder::new(Cursor::new(&bytes[..])).unwrap();
    assert_eq!(dec.get_tag_ascii_string(Tag::GdalNodata).unwrap(), "-999");
    let comp: u16 = dec.get_tag_unsigned(Tag::Compression).unwrap();
    assert_eq!(comp, 8, "deflate");
    // Without geo tags, none are written.
    write_disparity_tiff(&p, &plane, None).unwrap();
    assert_eq!(read_raster(&p).unwrap().geo, None);
}

#[test]
fn raster_tiff_png_roundtrip_and_intensity() {
    let t = tmp();
    let rgb = Raster {
        width: 5,
        height: 4,
        bands: 3,
        bit_depth: 8,
        data: (0..60).map(|i| ((i * 13) % 256) as f32).collect(),
        geo: Some(GeoTags {
            pixel_scale: Some(vec![0.5, 0.5, 0.0]),
            ..Default::default()
        }),
    };
    let p = t.path().join("a.tif");
    write_raster_tiff(&p, &rgb).unwrap();
    assert_eq!(read_raster(&p).unwrap(), rgb);
    let q = t.path().join("a.png");
    write_raster_png(&q, &rgb).unwrap();
    assert_eq!(
        read_raster(&q).unwrap(),
        Raster {
            geo: None,
            ..rgb.clone()
        }
    );
    let i = rgb.intensity(&p).unwrap();
    let px0 = (0.0 + 13.0 + 26.0) / 3.0 / 255.0;
    assert!((i.data[0] - px0).abs() < 1e-7);
    assert!(i.data.iter().all(|v| (0.0..=1.0).contains(v)));
    let grey = Raster {
        bands: 1,
        data: rgb.data[..20].to_vec(),
        geo: None,
        ..rgb.clone()
    };
    write_raster_tiff(&p, &grey).unwrap();
    assert_eq!(read_raster(&p).unwrap(), grey);
    write_raster_png(&q, &grey).unwrap();
    assert_eq!(read_raster(&q).unwrap(), grey);
    // Only 8-bit 1/3-band rasters are written.
    let rgba = Raster {
        bands: 4,
        data: vec![0.0; 80],
        ..rgb.clone()
    };
    assert!(matches!(
        write_raster_png(&q, &rgba),
        Err(Error::Unsupported { .. })
    ));
    // Gray preview PNG, clamped.
    let g = Plane::new(3, 1, vec![-1.0, 0.5, f32::NAN]);
    write_gray_png(&q, &g).unwrap();
    assert_eq!(read_raster(&q).unwrap().data, vec![0.0, 128.0, 0.0]);
}

#[test]
fn sixteen_bit_lzw_rgba_and_float() {
    let t = tmp();
    // 16-bit grey, LZW.
    let mut c = Cursor::new(Vec::new());
    let data16: Vec<u16> = (0..12).map(|i| i * 5000).collect();
    TiffEncoder::new(&mut c)
        .unwrap()
        .with_compression(Compression::Lzw)
        .write_image::<colortype::Gray16>(4, 3, &data16)
        .unwrap();
    let p = write(t.path(), "g16.tif", &c.into_inner());
    let r = read_raster(&p).unwrap();
    assert_eq!((r.bands, r.bit_depth), (1, 16));
    let i = r.intensity(&p).unwrap();
    assert!((i.data[11] - 55000.0 / 65535.0).abs() < 1e-6);
    // RGBA: intensity ignores the 4th band.
    let mut c = Cursor::new(Vec::new());
    let rgba: Vec<u8> = [30u8, 60, 90, 255].repeat(4);
    TiffEncoder::new(&mut c)
        .unwrap()
        .write_image::<colortype::RGBA8>(2, 2, &rgba)
        .unwrap();
    let p = write(t.path(), "rgba.tif", &c.into_inner());
    let r = read_raster(&p).unwrap();
    assert_eq!(r.bands, 4);
    assert!((r.intensity(&p).unwrap().data[0] - 60.0 / 255.0).abs() < 1e-7);
    // 16-bit RGB PNG.
    let img = image::ImageBuffer::<image::Rgb<u16>, _>::from_raw(
        2,
        1,
        vec![0u16, 65535, 65535, 100, 200, 300],
    )
    .unwrap();
    let p = t.path().join("c16.png");
    image::DynamicImage::ImageRgb16(img).save(&p).unwrap();
    let r = read_raster(&p).unwrap();
    assert_eq!((r.bands, r.bit_depth), (3, 16));
    assert!((r.intensity(&p).unwrap().data[0] - 2.0 / 3.0).abs() < 1e-6);
    // Float single band is passed through; NaN is reported with count and location.
    let mut f = Plane::new(3, 2, vec![0.1, 0.2, 0.3, 0.4, 0.5, 0.6]);
    let p = t.path().join("f.tif");
    write_disparity_tiff(&p, &f, None).unwrap();
    let r = read_raster(&p).unwrap();
    assert_eq!(r.intensity(&p).unwrap(), f);
    f.data[4] = f32::NAN;
    f.data[5] = f32::NEG_INFINITY;
    write_disparity_tiff(&p, &f, None).unwrap();
    match read_raster(&p).unwrap().intensity(&p) {
        Err(Error::NonFinite {
            count: 2,
            x: 1,
            y: 1,
            ..
        }) => {}
        other => panic!("{other:?}"),
    }
}

#[test]
fn tiled_and_unsupported_layouts() {
    let t = tmp();
    // 20x19 grey in 16x16 tiles: partial tiles at the right and bottom edges.
    let v = |x: u32, y: u32| ((x * 7 + y * 3) % 256) as u8;
    let tiled = handmade_tiff(20, 19, 1, 8, 1, 1, Some(16), |x, y, _| vec![v(x, y)]);
    let p = write(t.path(), "tiled.tif", &tiled);
    let r = read_raster(&p).unwrap();
    assert_eq!((r.width, r.height, r.bands, r.bit_depth), (20, 19, 1, 8));
    for y in 0..19 {
        for x in 0..20 {
            assert_eq!(r.data[(y * 20 + x) as usize], v(x, y) as f32);
        }
    }
    // Tiled RGB 16-bit.
    let tiled = handmade_tiff(17, 5, 3, 16, 1, 2, Some(16), |x, y, s| {
        ((x * 1000 + y * 10 + s as u32) as u16)
            .to_le_bytes()
            .to_vec()
    });
    let p = write(t.path(), "tiled16.tif", &tiled);
    let r = read_raster(&p).unwrap();
    assert_eq!((r.bands, r.bit_depth), (3, 16));
    assert_eq!(r.data[(4 * 17 + 16) * 3 + 2], (16000 + 40 + 2) as f32);
    let cases: Vec<(&str, Vec<u8>)> = vec![
        (
            "two.tif",
            handmade_tiff(4, 4, 2, 8, 1, 1, None, |_, _, _| vec![1]),
        ),
        (
            "five.tif",
            handmade_tiff(4, 4, 5, 8, 1, 1, None, |_, _, _| vec![1]),
        ),
        (
            "u32.tif",
            handmade_tiff(4, 4, 1, 32, 1, 1, None, |_, _, _| vec![1, 0, 0, 0]),
        ),
        (
            "f32rgb.tif",
            handmade_tiff(4, 4, 3, 32, 3, 2, None, |_, _, _| {
                1.0f32.to_le_bytes().to_vec()
            }),
        ),
        (
            "i16.tif",
            handmade_tiff(4, 4, 1, 16, 2, 1, None, |_, _, _| vec![1, 0]),
        ),
    ];
    for (name, bytes) in cases {
        let p = write(t.path(), name, &bytes);
        match read_raster(&p) {
            Err(Error::Unsupported { .. }) => {}
            other => panic!("{name}: {other:?}"),
        }
    }
    // 2-band PNG (grey + alpha).
    let p = t.path().join("la.png");
    image::DynamicImage::ImageLumaA8(image::ImageBuffer::from_raw(1, 1, vec![1u8, 2]).unwrap())
        .save(&p)
        .unwrap();
    assert!(matches!(read_raster(&p), Err(Error::Unsupported { .. })));
    // A 3-band image is no disparity map.
    let p = write(
        t.path(),
        "rgb.tif",
        &handmade_tiff(2, 2, 3, 8, 1, 2, None, |_, _, _| vec![0]),
    );
    assert!(matches!(read_disparity(&p), Err(Error::Unsupported { .. })));
}

#[test]
fn missing_truncated_and_corrupt_files_are_errors_not_panics() {
    let t = tmp();
    assert!(matches!(
        read_raster(&t.path().join("nope.tif")),
        Err(Error::Io { .. })
    ));
    assert!(matches!(
        read_disparity(&t.path().join("nope.tif")),
        Err(Error::Io { .. })
    ));
    let junk = write(t.path(), "junk.tif", b"hello world");
    assert!(matches!(read_raster(&junk), Err(Error::Decode { .. })));
    let mut sources: Vec<(String, Vec<u8>, bool)> = Vec::new();
    // Deflate RGB, deflate float, LZW grey, tiled, PNG, PFM.
    let rgb = Raster {
        width: 64,
        height: 48,
        bands: 3,
        bit_depth: 8,
        data: (0..64 * 48 * 3).map(|i| ((i * 31) % 251) as f32).collect(),
        geo: None,
    };
    let p = t.path().join("rgb.tif");
    write_raster_tiff(&p, &rgb).unwrap();
    sources.push(("rgb.tif".into(), std::fs::read(&p).unwrap(), false));
    let d = Plane::new(
        64,
        48,
        (0..64 * 48).map(|i| (i as f32).sin() * 20.0).collect(),
    );
    write_disparity_tiff(&p, &d, None).unwrap();
    sources.push(("disp.tif".into(), std::fs::read(&p).unwrap(), true));
    let mut c = Cursor::new(Vec::new());
    let g: Vec<u8> = (0..64 * 48).map(|i| (i % 256) as u8).collect();
    TiffEncoder::new(&mut c)
        .unwrap()
        .with_compression(Compression::Lzw)
        .write_image::<colortype::Gray8>(64, 48, &g)
        .unwrap();
    sources.push(("lzw.tif".into(), c.into_inner(), false));
    sources.push((
        "tiled.tif".into(),
        handmade_tiff(48, 48, 1, 8, 1, 1, Some(16), |x, y, _| vec![(x ^ y) as u8]),
        false,
    ));
    let q = t.path().join("rgb.png");
    write_raster_png(&q, &rgb).unwrap();
    sources.push(("rgb.png".into(), std::fs::read(&q).unwrap(), false));
    let mut pfm = b"Pf\n8 6\n-1.0\n".to_vec();
    for i in 0..48 {
        pfm.extend((i as f32).to_le_bytes());
    }
    sources.push(("d.pfm".into(), pfm, true));
    for (name, bytes, is_disp) in sources {
        let n = bytes.len();
        let full = write(t.path(), &format!("full_{name}"), &bytes);
        let mut cuts: Vec<usize> = (0..40).map(|k| k * n / 40).collect();
        cuts.extend([1, 4, 7, 8, 9, 16, n - 1, n - 2, n - 100]);
        let mut complete = 0;
        for cut in cuts {
            let path = write(t.path(), &format!("cut_{cut}_{name}"), &bytes[..cut]);
            let read = |path: &Path| {
                if is_disp {
                    read_disparity(path).map(|d| d.data)
                } else {
                    read_raster(path).map(|r| r.data)
                }
            };
            let res = std::panic::catch_unwind(|| read(&path));
            match res {
                Ok(Err(Error::Decode { .. })) => {}
                // Only tile padding or the PNG end chunk was cut: the pixels are complete.
                Ok(Ok(v)) if v == read(&full).unwrap() => complete += 1,
                Ok(Ok(_)) => panic!("{name} cut at {cut}/{n}: wrong pixels, no error"),
                Ok(Err(e)) => panic!("{name} cut at {cut}/{n}: {e:?}"),
                Err(_) => panic!("{name} cut at {cut}/{n}: decoder panicked"),
            }
        }
        assert!(
            complete <= 2,
            "{name}: {complete} truncations went unnoticed"
        );
    }
}

#[test]
fn pfm_orientation_and_endianness() {
    let t = tmp();
    // 3x2, rows stored bottom-to-top: stored row 0 is image row 1.
    let stored = [4.0f32, 5.0, 6.0, 1.0, 2.0, 3.0];
    let mut le = b"Pf\n3 2\n-1.0\n".to_vec();
    let mut be = b"Pf 3 2 1.0\n".to_vec();
    for v in stored {
        le.extend(v.to_le_bytes());
        be.extend(v.to_be_bytes());
    }
    for (name, bytes) in [("le.pfm", le), ("be.pfm", be)] {
        let p = write(t.path(), name, &bytes);
        let d = read_disparity(&p).unwrap();
        assert_eq!(
            d,
            Plane::new(3, 2, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]),
            "{name}"
        );
    }
    // Colour PFM: the first channel is the disparity.
    let mut pf = b"PF\n1 1\n-1\n".to_vec();
    for v in [7.0f32, 8.0, 9.0] {
        pf.extend(v.to_le_bytes());
    }
    assert_eq!(
        read_disparity(&write(t.path(), "c.pfm", &pf)).unwrap().data,
        vec![7.0]
    );
    assert!(matches!(
        read_raster(&write(t.path(), "x.pfm", &pf)),
        Err(Error::Unsupported { .. })
    ));
    // our writer round-trips, -999 and all
    let plane = Plane::new(3, 2, vec![1.5, -2.0, 3.0, -999.0, 5.0, 6.25]);
    let p = t.path().join("w.pfm");
    write_pfm(&p, &plane).unwrap();
    assert_eq!(read_disparity(&p).unwrap(), plane);
}
