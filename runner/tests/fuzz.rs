//! A seeded mutation fuzzer over the input decoders, in the normal test suite: a few hundred
//! mutations (bit flips, overwritten bytes and words, truncations, duplicated slices) of small
//! TIFF and PNG inputs of every layout the project writes or reads. Each one must decode or fail
//! with an error — no panic, no abort, no hang (a per-input time limit) — and every tenth one
//! also runs through `cbem-run infer` end to end: exit code 0 or 1, one error line, no output or
//! temporary file left behind.
//!
//! `CBEM_FUZZ_CASES=N` sets the number of mutations (default 300, about 10 s);
//! `scripts/fuzz.sh` runs a long campaign with it and reports the seed of any failure.

mod common;

use cbem_core::io::tiff::{SampleType, Source, StripWriter, TileWriter};
use common::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Duration;

/// The longest one input may take to decode (the slowest seed takes about 50 ms).
const PER_INPUT_LIMIT: Duration = Duration::from_secs(10);

/// The seed inputs: (name, bytes).
fn seeds(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let (w, h) = (40usize, 24usize);
    let grey = texture(w, h, 0);
    let rgb: Vec<u8> = grey.iter().flat_map(|&v| [v, v / 2, 255 - v]).collect();
    let rgba: Vec<u8> = grey.iter().flat_map(|&v| [v, v, v, v | 1]).collect();
    let mut out = vec![
        (
            "grey.tif".into(),
            tiff8(w as u32, h as u32, 1, 1, &grey, geo_fields(1.0, 2.0), None),
        ),
        (
            "rgb.tif".into(),
            tiff8(
                w as u32,
                h as u32,
                3,
                2,
                &rgb,
                vec![Field::ascii(42113, "0")],
                None,
            ),
        ),
        (
            "rgba.tif".into(),
            tiff8(
                w as u32,
                h as u32,
                4,
                2,
                &rgba,
                vec![Field::short(338, &[2])],
                None,
            ),
        ),
    ];
    // the project's own writers: a deflated striped 8-bit and a deflated tiled float32 TIFF
    let strip = dir.join("strip.tif");
    let mut sw = StripWriter::create(&strip, w, h, SampleType::U8, None, None).unwrap();
    sw.push_u8(&grey).unwrap();
    sw.finish().unwrap();
    let tiled = dir.join("tiled.tif");
    let mut tw =
        TileWriter::create(&tiled, w, h, (16, 16), SampleType::F32, Some("-999"), None).unwrap();
    let f: Vec<f32> = grey.iter().map(|&v| f32::from(v) / 255.0).collect();
    tw.put_f32(0, 0, w, h, &f).unwrap();
    tw.finish().unwrap();
    for p in [strip, tiled] {
        out.push((
            p.file_name().unwrap().to_string_lossy().into(),
            std::fs::read(&p).unwrap(),
        ));
    }
    for (name, img) in [
        (
            "grey.png",
            image::DynamicImage::ImageLuma8(
                image::GrayImage::from_raw(w as u32, h as u32, grey.clone()).unwrap(),
            ),
        ),
        (
            "rgba.png",
            image::DynamicImage::ImageRgba8(
                image::RgbaImage::from_raw(w as u32, h as u32, rgba.clone()).unwrap(),
            ),
        ),
    ] {
        let mut bytes = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .unwrap();
        out.push((name.into(), bytes));
    }
    out
}

/// One random mutation of `b`.
fn mutate(b: &[u8], rng: &mut ChaCha8Rng) -> Vec<u8> {
    let mut m = b.to_vec();
    for _ in 0..rng.random_range(1..=4) {
        let n = m.len().max(1);
        match rng.random_range(0..6) {
            0 => {
                let i = rng.random_range(0..n);
                if let Some(v) = m.get_mut(i) {
                    *v ^= 1 << rng.random_range(0..8);
                }
            }
            1 => {
                let i = rng.random_range(0..n);
                if let Some(v) = m.get_mut(i) {
                    *v = [0u8, 0xff, 0x7f, 0x80][rng.random_range(0..4)];
                }
            }
            2 => {
                // a 32-bit word: offsets, counts and sizes live in those
                let i = rng.random_range(0..n);
                let word: u32 =
                    [0, 1, 8, u32::MAX, 0x7fff_ffff, rng.random()][rng.random_range(0..6)];
                for (k, byte) in word.to_le_bytes().iter().enumerate() {
                    if let Some(v) = m.get_mut(i + k) {
                        *v = *byte;
                    }
                }
            }
            3 => m.truncate(rng.random_range(0..n)),
            4 => {
                let a = rng.random_range(0..n);
                let len = rng.random_range(0..64).min(m.len().saturating_sub(a));
                let piece: Vec<u8> = m[a..a + len].to_vec();
                let at = rng.random_range(0..=m.len());
                m.splice(at..at, piece);
            }
            _ => {
                // the first 16 bytes: headers and the IFD pointer
                let i = rng.random_range(0..16.min(n));
                if let Some(v) = m.get_mut(i) {
                    *v = rng.random();
                }
            }
        }
    }
    m
}

/// Decodes `path` as the runner does (open, full scan, a few windows) and the whole-image
/// reader; `Ok` whether decoding succeeded or failed with an error.
fn decode_all(path: &Path) {
    if let Ok(mut s) = Source::open(path) {
        let (w, h) = (s.width, s.height);
        if s.scan().is_ok() {
            for (x, y) in [
                (0, 0),
                (w / 2, h / 2),
                (w.saturating_sub(8), h.saturating_sub(8)),
            ] {
                let _ = s.window(x, (x + 16).min(w), y, (y + 16).min(h));
            }
        }
    }
    if let Ok(r) = cbem_core::io::read_raster(path) {
        let _ = r.intensity(path);
    }
}

/// Runs `decode_all` on another thread under the time limit; Err describes a panic or a hang.
fn decode_guarded(path: PathBuf) -> Result<(), String> {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let r = std::panic::catch_unwind(|| decode_all(&path));
        let _ = tx.send(r.is_ok());
    });
    match rx.recv_timeout(PER_INPUT_LIMIT) {
        Ok(true) => Ok(()),
        Ok(false) => Err("panicked".into()),
        Err(_) => Err(format!("no answer within {PER_INPUT_LIMIT:?}")),
    }
}

#[test]
fn mutated_inputs_never_panic_hang_or_leave_files() {
    let cases: usize = std::env::var("CBEM_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(300);
    let seed: u64 = std::env::var("CBEM_FUZZ_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20261216);
    let d = tempfile::tempdir().unwrap();
    let seeds = seeds(d.path());
    // the right view every end-to-end run pairs with (a valid 40 x 24 grey TIFF)
    let right = d.path().join("right.tif");
    std::fs::write(&right, &seeds[0].1).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut failures = Vec::new();
    for case in 0..cases {
        let (name, base) = &seeds[case % seeds.len()];
        let bytes = mutate(base, &mut rng);
        let input = d.path().join(format!("in-{case}-{name}"));
        std::fs::write(&input, &bytes).unwrap();
        if let Err(why) = decode_guarded(input.clone()) {
            failures.push(format!(
                "case {case} (seed {seed}, from {name}): decoding {why}"
            ));
            continue;
        }
        if case % 10 == 0 {
            let out = d.path().join("out.tif");
            let o = infer(
                &input,
                &right,
                &out,
                &["--score", s(&d.path().join("score.tif"))],
            );
            let err = String::from_utf8_lossy(&o.stderr);
            let code = o.status.code();
            let lines = err.lines().filter(|l| !l.starts_with("warning: ")).count();
            let ok = match code {
                Some(0) => true,
                Some(1) => lines == 1 && err.contains("error: ") && !out.exists(),
                _ => false,
            };
            if !ok || err.contains("panicked") || !temp_files(d.path()).is_empty() {
                failures.push(format!(
                    "case {case} (seed {seed}, from {name}): cbem-run {code:?}: {err}"
                ));
            }
            let _ = std::fs::remove_file(&out);
            let _ = std::fs::remove_file(d.path().join("score.tif"));
        }
        let _ = std::fs::remove_file(&input);
    }
    assert!(
        failures.is_empty(),
        "{} of {cases} failed:\n{}",
        failures.len(),
        failures.join("\n")
    );
}
