//! The ten hostile-input cases of the hardening issue, end to end on `cbem-run`, each named by
//! its case: the right behaviour (decode correctly, or refuse with one line), never a silent
//! wrong answer or a file left behind.

mod common;

use cbem_core::io::{read_disparity, read_raster};
use common::*;
use std::path::{Path, PathBuf};
use std::process::Command;

const W: u32 = 64;
const H: u32 = 48;

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

/// A plain grey pair (uncompressed TIFFs) in `dir`.
fn grey_pair(dir: &Path) -> (PathBuf, PathBuf) {
    let (w, h) = (W as usize, H as usize);
    let l = tiff8(W, H, 1, 1, &texture(w, h, 0), vec![], None);
    let r = tiff8(W, H, 1, 1, &texture(w, h, 2), vec![], None);
    (write(dir, "l.tif", &l), write(dir, "r.tif", &r))
}

fn json(out: &std::process::Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Case 1: four samples, the 4th unspecified (not alpha), with Predictor 2 decode to garbage in
/// tiff 0.11: refused in one line. The same layout with an alpha 4th sample decodes.
#[test]
fn case1_four_band_predictor_tiff_is_refused_not_misread() {
    let d = tempfile::tempdir().unwrap();
    let (_, r) = grey_pair(d.path());
    let px: Vec<u8> = texture(W as usize, H as usize, 0)
        .iter()
        .flat_map(|&v| [v, v, v, 255])
        .collect();
    let bad = tiff8(
        W,
        H,
        4,
        2,
        &px,
        vec![Field::short(338, &[0]), Field::short(317, &[2])],
        None,
    );
    let bad = write(d.path(), "rgbx.tif", &bad);
    let out = d.path().join("d.tif");
    assert_one_line_error(&infer(&bad, &r, &out, &[]), "Predictor 2");
    assert!(!out.exists() && temp_files(d.path()).is_empty());
    // the training-side whole-image decoder refuses it too
    let e = read_raster(&bad).unwrap_err().to_string();
    assert!(e.contains("Predictor 2"), "{e}");
    // without the predictor it is refused too (the decoder drops the 4th sample and, on this
    // single-strip layout, misaligns the rest: checked before the refusal existed)
    let plain = tiff8(W, H, 4, 2, &px, vec![Field::short(338, &[0])], None);
    let plain = write(d.path(), "rgbx-plain.tif", &plain);
    assert_one_line_error(&infer(&plain, &r, &out, &[]), "not marked as alpha");
    // marked as alpha, the same bytes decode and equal the grey view
    let alpha = tiff8(W, H, 4, 2, &px, vec![Field::short(338, &[2])], None);
    let alpha = write(d.path(), "rgba.tif", &alpha);
    let a = read_raster(&alpha).unwrap().intensity(&alpha).unwrap();
    let g = d.path().join("l.tif");
    let grey = read_raster(&g).unwrap().intensity(&g).unwrap();
    // (v + v + v) / 765 against v / 255: equal up to the last bit of f32
    let bad = a
        .data
        .iter()
        .zip(&grey.data)
        .position(|(x, y)| (x - y).abs() > 1e-6);
    assert!(
        bad.is_none(),
        "RGBA differs from grey at {bad:?}: {:?} vs {:?}",
        &a.data[..4],
        &grey.data[..4]
    );
}

/// Case 2: an output that is a FIFO or a symbolic link is refused, the node left as it was.
#[test]
fn case2_non_regular_outputs_are_refused() {
    let d = tempfile::tempdir().unwrap();
    let (l, r) = grey_pair(d.path());
    let fifo = d.path().join("fifo.tif");
    assert!(Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    assert_one_line_error(&infer(&l, &r, &fifo, &[]), "is a FIFO");
    let target = write(d.path(), "target.tif", b"keep");
    let link = d.path().join("link.tif");
    std::os::unix::fs::symlink(&target, &link).unwrap();
    assert_one_line_error(&infer(&l, &r, &link, &[]), "symbolic link");
    let score = d.path().join("s.tif");
    let out = d.path().join("d.tif");
    assert_one_line_error(&infer(&l, &r, &out, &["--score", s(&link)]), "--score");
    assert!(std::fs::symlink_metadata(&fifo)
        .unwrap()
        .file_type()
        .is_fifo_like());
    assert!(std::fs::symlink_metadata(&link)
        .unwrap()
        .file_type()
        .is_symlink());
    assert_eq!(std::fs::read(&target).unwrap(), b"keep");
    assert!(!out.exists() && !score.exists() && temp_files(d.path()).is_empty());
}

trait FifoLike {
    fn is_fifo_like(&self) -> bool;
}

impl FifoLike for std::fs::FileType {
    fn is_fifo_like(&self) -> bool {
        std::os::unix::fs::FileTypeExt::is_fifo(self)
    }
}

/// Case 3: SIGTERM, SIGINT and SIGHUP mid-run remove the run's temporary files (exit 128 +
/// signal); a temporary file of a dead process (SIGKILL) is removed by the next run.
#[test]
fn case3_signals_remove_temp_files_and_stale_ones_go_next_run() {
    let d = tempfile::tempdir().unwrap();
    let (w, h) = (1536usize, 1536usize);
    let l = write(
        d.path(),
        "l.tif",
        &tiff8(w as u32, h as u32, 1, 1, &texture(w, h, 0), vec![], None),
    );
    let r = write(
        d.path(),
        "r.tif",
        &tiff8(w as u32, h as u32, 1, 1, &texture(w, h, 2), vec![], None),
    );
    let out = d.path().join("d.tif");
    for (sig, num) in [("TERM", 15), ("INT", 2), ("HUP", 1)] {
        // 32 px tiles: over two thousand graph runs, seconds of work to interrupt
        let args = infer_args(
            &l,
            &r,
            &out,
            &[
                "--tile",
                "32",
                "--margin",
                "8",
                "--score",
                s(&d.path().join("s.tif")),
            ],
        );
        let mut child = Command::new(env!("CARGO_BIN_EXE_cbem-run"))
            .args(&args)
            .env_remove("ORT_DYLIB_PATH")
            .stderr(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let t = std::time::Instant::now();
        while temp_files(d.path()).len() < 2 {
            assert!(t.elapsed().as_secs() < 30, "no temporary outputs appeared");
            assert!(
                child.try_wait().unwrap().is_none(),
                "finished before the signal"
            );
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        let pid = child.id().to_string();
        assert!(Command::new("kill")
            .args(["-s", sig, &pid])
            .status()
            .unwrap()
            .success());
        let status = child.wait().unwrap();
        assert_eq!(status.code(), Some(128 + num), "SIG{sig}: {status:?}");
        assert!(
            temp_files(d.path()).is_empty(),
            "SIG{sig} left {:?}",
            temp_files(d.path())
        );
        assert!(!out.exists());
    }
    // a dead process's leftovers (4194304 is above Linux's pid_max, never a live process)
    let stale = write(d.path(), ".d.tif.4194304.tmp", b"partial");
    let small = d.path().join("small");
    std::fs::create_dir(&small).unwrap();
    let (sl, sr) = grey_pair(&small);
    let o = infer(&sl, &sr, &out, &[]);
    assert!(o.status.success());
    let _ = (sl, sr);
    assert!(!stale.exists() && temp_files(d.path()).is_empty());
}

/// Case 4: a huge margin is the whole scene, not a panic; a tile whose graph cannot fit in the
/// memory the process may use is refused before anything is read or written.
#[test]
fn case4_huge_margin_and_hopeless_tile_are_clean() {
    let d = tempfile::tempdir().unwrap();
    let (l, r) = grey_pair(d.path());
    let out = d.path().join("d.tif");
    let a = json(&infer(
        &l,
        &r,
        &out,
        &["--json", "--margin", "18446744073709551615", "--tile", "16"],
    ));
    assert_eq!(a["tiles"], 12);
    let (w, h) = (3072usize, 3072usize);
    let bl = write(
        d.path(),
        "bl.tif",
        &tiff8(w as u32, h as u32, 1, 1, &texture(w, h, 0), vec![], None),
    );
    let br = write(
        d.path(),
        "br.tif",
        &tiff8(w as u32, h as u32, 1, 1, &texture(w, h, 2), vec![], None),
    );
    let args = infer_args(&bl, &br, &out, &["--tile", "0"]).join(" ");
    let o = Command::new("sh")
        .arg("-c")
        .arg(format!(
            "ulimit -v 1500000; exec {} {args}",
            env!("CARGO_BIN_EXE_cbem-run")
        ))
        .env_remove("ORT_DYLIB_PATH")
        .output()
        .unwrap();
    assert_one_line_error(&o, "--tile needs at least");
    assert!(temp_files(d.path()).is_empty());
}

/// Case 5: more threads than cores are capped, with a warning.
#[test]
fn case5_threads_are_capped_at_the_cores() {
    let d = tempfile::tempdir().unwrap();
    let (l, r) = grey_pair(d.path());
    let mut args = vec!["--json".to_string(), "--threads".into(), "1000".into()];
    args.extend(infer_args(&l, &r, &d.path().join("d.tif"), &[]));
    let o = cbem_run(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let cores = std::thread::available_parallelism().unwrap().get();
    assert_eq!(json(&o)["threads"], cores);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("warning: --threads 1000 capped"), "{err}");
}

/// A copy of the fixture model with `edit` applied to its model.json.
fn model_with(dir: &Path, edit: impl Fn(&mut serde_json::Value)) -> PathBuf {
    let m = dir.join("model");
    std::fs::create_dir_all(&m).unwrap();
    std::fs::copy(fixture("shift/core.onnx"), m.join("core.onnx")).unwrap();
    let mut v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(fixture("shift/model.json")).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(m.join("model.json"), v.to_string()).unwrap();
    m
}

/// Case 6: reversed or absurd model ranges, a listed file outside the folder, and a requested
/// range beyond the scene are refused with what is wrong.
#[test]
fn case6_manifest_and_ranges_are_validated() {
    let d = tempfile::tempdir().unwrap();
    let (l, r) = grey_pair(d.path());
    let out = d.path().join("d.tif");
    for (range, phrase) in [((8.0, -8.0), "min below max"), ((-1e30, 8.0), "within")] {
        let m = model_with(d.path(), |v| {
            v["disparity_range"] = serde_json::json!({"min": range.0, "max": range.1})
        });
        assert_one_line_error(&infer(&l, &r, &out, &["--model", s(&m)]), phrase);
    }
    let m = model_with(d.path(), |v| {
        v["core"]["file"] = "../../../etc/passwd".into()
    });
    assert_one_line_error(
        &infer(&l, &r, &out, &["--model", s(&m)]),
        "not a plain file name",
    );
    assert_one_line_error(
        &infer(
            &l,
            &r,
            &out,
            &["--min-disp", "100000", "--max-disp", "100008"],
        ),
        "beyond the scene",
    );
    assert!(!out.exists() && temp_files(d.path()).is_empty());
}

/// Case 7: GDAL_NODATA and an alpha band are honoured: those pixels come out -999.
#[test]
fn case7_nodata_and_alpha_pixels_come_out_invalid() {
    let d = tempfile::tempdir().unwrap();
    let (w, h) = (W as usize, H as usize);
    let mut px = texture(w, h, 0);
    for y in 10..20 {
        for x in 30..50 {
            px[y * w + x] = 0;
        }
    }
    let hole = |x: usize, y: usize| (30..50).contains(&x) && (10..20).contains(&y);
    let nd = tiff8(W, H, 1, 1, &px, vec![Field::ascii(42113, "0")], None);
    let l = write(d.path(), "nd.tif", &nd);
    let r = write(
        d.path(),
        "r.tif",
        &tiff8(W, H, 1, 1, &texture(w, h, 2), vec![], None),
    );
    let out = d.path().join("d.tif");
    assert!(infer(&l, &r, &out, &[]).status.success());
    let disp = read_disparity(&out).unwrap();
    for y in 0..h {
        for x in 0..w {
            let v = disp.data[y * w + x];
            if hole(x, y) {
                assert_eq!(v, -999.0, "({x},{y})");
            } else if px[y * w + x] != 0 {
                assert_eq!(v, 2.5, "({x},{y})");
            }
        }
    }
    // the same hole as alpha 0 in an RGBA TIFF (ExtraSamples 2)
    let rgba: Vec<u8> = texture(w, h, 0)
        .iter()
        .enumerate()
        .flat_map(|(i, &v)| [v, v, v, if hole(i % w, i / w) { 0 } else { 255 }])
        .collect();
    let a = write(
        d.path(),
        "a.tif",
        &tiff8(W, H, 4, 2, &rgba, vec![Field::short(338, &[2])], None),
    );
    assert!(infer(&a, &r, &out, &[]).status.success());
    let disp = read_disparity(&out).unwrap();
    for (i, &v) in disp.data.iter().enumerate() {
        assert_eq!(
            v,
            if hole(i % w, i / w) { -999.0 } else { 2.5 },
            "pixel {i}"
        );
    }
}

/// Case 8: `--right-out` carries the right view's georeferencing, `--out` the left's.
#[test]
fn case8_right_outputs_carry_the_right_views_georeferencing() {
    let d = tempfile::tempdir().unwrap();
    let (w, h) = (W as usize, H as usize);
    let l = write(
        d.path(),
        "l.tif",
        &tiff8(
            W,
            H,
            1,
            1,
            &texture(w, h, 0),
            geo_fields(350000.0, 4e6),
            None,
        ),
    );
    let r = write(
        d.path(),
        "r.tif",
        &tiff8(
            W,
            H,
            1,
            1,
            &texture(w, h, 2),
            geo_fields(351000.0, 4e6),
            None,
        ),
    );
    let (out, right) = (d.path().join("d.tif"), d.path().join("rd.tif"));
    assert!(infer(&l, &r, &out, &["--right-out", s(&right)])
        .status
        .success());
    let tie = |p: &Path| read_raster(p).unwrap().geo.unwrap().tiepoint.unwrap()[3];
    assert_eq!(tie(&out), 350000.0);
    assert_eq!(tie(&right), 351000.0);
}

/// Case 9: a strip byte count of 0 or a strip offset inside the header is refused.
#[test]
fn case9_zero_strip_count_and_header_offset_are_refused() {
    let d = tempfile::tempdir().unwrap();
    let (_, r) = grey_pair(d.path());
    let px = texture(W as usize, H as usize, 0);
    let out = d.path().join("d.tif");
    for (strip, phrase) in [
        ((8, 0), "byte count of 0"),
        ((0, W * H), "inside the TIFF header"),
    ] {
        let l = write(
            d.path(),
            "bad.tif",
            &tiff8(W, H, 1, 1, &px, vec![], Some(strip)),
        );
        assert_one_line_error(&infer(&l, &r, &out, &[]), phrase);
        let e = read_raster(&l).unwrap_err().to_string();
        assert!(e.contains(phrase), "{e}");
    }
    assert!(!out.exists() && temp_files(d.path()).is_empty());
}

/// Case 10: the same file twice, and a constant view, run with a warning each.
#[test]
fn case10_degenerate_pairs_warn() {
    let d = tempfile::tempdir().unwrap();
    let (l, r) = grey_pair(d.path());
    let out = d.path().join("d.tif");
    let o = infer(&l, &l, &out, &[]);
    assert!(o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("warning: left and right are the same file"),
        "{err}"
    );
    let flat = write(
        d.path(),
        "flat.tif",
        &tiff8(W, H, 1, 1, &vec![77; (W * H) as usize], vec![], None),
    );
    let o = infer(&flat, &r, &out, &["--json"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("warning: the left view is constant"), "{err}");
    assert_eq!(json(&o)["warnings"].as_array().unwrap().len(), 1);
}
