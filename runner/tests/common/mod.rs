//! Helpers shared by the hostile-input, fuzz and property tests: running `cbem-run` on the
//! committed fixture model (disparity 2.5 everywhere, sigma |left - right|), the failure
//! contract, and a byte-level TIFF builder for files no encoder writes on purpose.

#![allow(dead_code)] // each test file uses its own subset

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The onnxruntime library the tests run with.
pub fn ort_lib() -> PathBuf {
    match cbem_runner::ort::locate(None) {
        Ok(l) => l.path,
        Err(e) => panic!("these tests need onnxruntime: {e} (run scripts/setup-ort.sh first)"),
    }
}

/// A committed fixture (runner/tests/fixtures).
pub fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// A path as &str.
pub fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 temp path")
}

/// `cbem-run ARGS`, with the process environment's library variable removed.
pub fn cbem_run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_cbem-run"))
        .args(args)
        .env_remove("ORT_DYLIB_PATH")
        .output()
        .expect("cannot start cbem-run")
}

/// The `infer` command line on the fixture model with the real library.
pub fn infer_args(left: &Path, right: &Path, out: &Path, extra: &[&str]) -> Vec<String> {
    let mut args: Vec<String> = ["--ort-lib", s(&ort_lib()), "infer"]
        .iter()
        .map(|a| a.to_string())
        .collect();
    for (k, v) in [("--left", left), ("--right", right), ("--out", out)] {
        args.push(k.into());
        args.push(s(v).into());
    }
    if !extra.contains(&"--model") {
        args.push("--model".into());
        args.push(s(&fixture("shift")).into());
    }
    args.extend(extra.iter().map(|a| a.to_string()));
    args
}

/// `cbem-run infer` on the fixture model.
pub fn infer(left: &Path, right: &Path, out: &Path, extra: &[&str]) -> Output {
    let args = infer_args(left, right, out, extra);
    cbem_run(&args.iter().map(String::as_str).collect::<Vec<_>>())
}

/// The failure contract: exit code 1, exactly one `error:` line containing `phrase`, no panic.
pub fn assert_one_line_error(out: &Output, phrase: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        out.status.code(),
        Some(1),
        "status {:?}, stderr: {stderr}",
        out.status
    );
    assert!(!stderr.contains("panicked"), "panic: {stderr}");
    let lines: Vec<&str> = stderr.lines().collect();
    assert_eq!(
        lines.len(),
        1,
        "want exactly one stderr line, got: {stderr}"
    );
    assert!(lines[0].starts_with("error: "), "{stderr}");
    println!("{}", lines[0]);
    assert!(
        lines[0].to_lowercase().contains(&phrase.to_lowercase()),
        "stderr {stderr:?} lacks {phrase:?}"
    );
}

/// Names of the files in `dir` that end in `.tmp`.
pub fn temp_files(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".tmp"))
        .collect()
}

/// A textured 8-bit grey view of `w` x `h` (`dx` shifts the pattern, for a right view).
pub fn texture(w: usize, h: usize, dx: usize) -> Vec<u8> {
    let f = |x: usize, y: usize| ((x * 37 + y * 91 + (x * y) % 13) % 251) as u8;
    (0..h)
        .flat_map(|y| (0..w).map(move |x| f(x + dx, y)))
        .collect()
}

/// One TIFF field: tag, type (2 ASCII, 3 SHORT, 4 LONG, 12 DOUBLE) and its value bytes.
pub struct Field {
    /// Tag number.
    pub tag: u16,
    /// TIFF field type.
    pub kind: u16,
    /// Value count.
    pub count: u32,
    /// Little-endian value bytes.
    pub bytes: Vec<u8>,
}

impl Field {
    /// SHORT values.
    pub fn short(tag: u16, v: &[u16]) -> Field {
        Field {
            tag,
            kind: 3,
            count: v.len() as u32,
            bytes: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }

    /// LONG values.
    pub fn long(tag: u16, v: &[u32]) -> Field {
        Field {
            tag,
            kind: 4,
            count: v.len() as u32,
            bytes: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }

    /// DOUBLE values.
    pub fn double(tag: u16, v: &[f64]) -> Field {
        Field {
            tag,
            kind: 12,
            count: v.len() as u32,
            bytes: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }

    /// ASCII text (NUL-terminated).
    pub fn ascii(tag: u16, t: &str) -> Field {
        let mut bytes = t.as_bytes().to_vec();
        bytes.push(0);
        Field {
            tag,
            kind: 2,
            count: bytes.len() as u32,
            bytes,
        }
    }
}

/// An uncompressed little-endian single-strip TIFF of `w` x `h` pixels with `spp` 8-bit samples
/// per pixel (`pixels` interleaved), photometric `photometric`, plus `extra` fields. With
/// `strip` the StripOffsets / StripByteCounts values are replaced (to write broken files).
pub fn tiff8(
    w: u32,
    h: u32,
    spp: u16,
    photometric: u16,
    pixels: &[u8],
    extra: Vec<Field>,
    strip: Option<(u32, u32)>,
) -> Vec<u8> {
    assert_eq!(pixels.len(), (w * h) as usize * spp as usize);
    let data_at = 8u32;
    let (off, cnt) = strip.unwrap_or((data_at, pixels.len() as u32));
    let mut fields = vec![
        Field::long(256, &[w]),
        Field::long(257, &[h]),
        Field::short(258, &vec![8; spp as usize]),
        Field::short(259, &[1]),
        Field::short(262, &[photometric]),
        Field::long(273, &[off]),
        Field::short(277, &[spp]),
        Field::long(278, &[h]),
        Field::long(279, &[cnt]),
        Field::short(284, &[1]),
    ];
    fields.extend(extra);
    fields.sort_by_key(|f| f.tag);
    let mut out = b"II\x2a\x00".to_vec();
    let ifd_at = data_at + pixels.len() as u32 + (pixels.len() as u32 & 1);
    out.extend_from_slice(&ifd_at.to_le_bytes());
    out.extend_from_slice(pixels);
    if pixels.len() % 2 == 1 {
        out.push(0);
    }
    // IFD, then the values that do not fit in 4 bytes
    let n = fields.len() as u32;
    let mut spill_at = ifd_at + 2 + n * 12 + 4;
    let mut spill = Vec::new();
    out.extend_from_slice(&(n as u16).to_le_bytes());
    for f in &fields {
        out.extend_from_slice(&f.tag.to_le_bytes());
        out.extend_from_slice(&f.kind.to_le_bytes());
        out.extend_from_slice(&f.count.to_le_bytes());
        if f.bytes.len() <= 4 {
            let mut v = f.bytes.clone();
            v.resize(4, 0);
            out.extend_from_slice(&v);
        } else {
            out.extend_from_slice(&spill_at.to_le_bytes());
            spill.extend_from_slice(&f.bytes);
            if f.bytes.len() % 2 == 1 {
                spill.push(0);
            }
            spill_at = ifd_at + 2 + n * 12 + 4 + spill.len() as u32;
        }
    }
    out.extend_from_slice(&0u32.to_le_bytes());
    out.extend_from_slice(&spill);
    out
}

/// GeoTIFF tags (pixel scale and tie point) placing the top-left pixel at (`x`, `y`).
pub fn geo_fields(x: f64, y: f64) -> Vec<Field> {
    vec![
        Field::double(33550, &[0.5, 0.5, 0.0]),
        Field::double(33922, &[0.0, 0.0, 0.0, x, y, 0.0]),
    ]
}
