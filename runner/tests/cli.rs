//! End-to-end tests of the `cbem-run` binary on the committed ONNX fixtures
//! (`tests/fixtures/make_fixture.py`): one successful run that checks the output, and one test per
//! failure mode, each asserting a single helpful `error:` line, exit code 1, no panic, and no output
//! file left behind.

use cbem_core::io::tiff::{write_raster_tiff, GeoTags};
use cbem_core::io::{read_disparity, read_raster};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

mod common;
use common::{assert_one_line_error, cbem_run, fixture, ort_lib, s};

/// The fixture's constant disparity (see make_fixture.py).
const FIXTURE_DISP: f32 = 2.5;
const W: u32 = 16;
const H: u32 = 12;

/// A textured left view and the right view shifted by 2 px, as 8-bit grey PNGs.
fn write_pair(dir: &Path, w: u32, h: u32) -> (PathBuf, PathBuf) {
    let f = |x: u32, y: u32| ((x * 37 + y * 91 + (x * y) % 13) % 256) as u8;
    let left = image::GrayImage::from_fn(w, h, |x, y| image::Luma([f(x, y)]));
    let right = image::GrayImage::from_fn(w, h, |x, y| image::Luma([f(x + 2, y)]));
    let (lp, rp) = (dir.join("left.png"), dir.join("right.png"));
    left.save(&lp).unwrap();
    right.save(&rp).unwrap();
    (lp, rp)
}

/// Runs `infer` on the fixture model with the real library unless `extra` overrides it.
fn infer(left: &Path, right: &Path, out: &Path, extra: &[&str]) -> Output {
    let lib = ort_lib();
    let model = fixture("shift");
    let mut args = vec![
        "infer",
        "--left",
        s(left),
        "--right",
        s(right),
        "--out",
        s(out),
    ];
    if !extra.contains(&"--model") {
        args.extend(["--model", s(&model)]);
    }
    if !extra.contains(&"--ort-lib") {
        args.extend(["--ort-lib", s(&lib)]);
    }
    args.extend_from_slice(extra);
    cbem_run(&args)
}

/// No output under its final name and no temporary sibling left in `dir`.
fn assert_no_output(dir: &Path, out: &Path) {
    assert!(!out.exists(), "{} was left behind", out.display());
    for e in std::fs::read_dir(dir).unwrap() {
        let name = e.unwrap().file_name().to_string_lossy().into_owned();
        assert!(
            !name.ends_with(".tmp"),
            "temporary file {name} left in {}",
            dir.display()
        );
    }
}

#[test]
fn infer_writes_disparity_preview_and_keeps_geotags() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = write_pair(dir.path(), W, H);
    // Re-save the left view as a GeoTIFF so that the tags' round trip can be checked.
    let mut raster = read_raster(&l).unwrap();
    let geo = GeoTags {
        pixel_scale: Some(vec![0.3, 0.3, 0.0]),
        tiepoint: Some(vec![0.0, 0.0, 0.0, 500000.0, 4000000.0, 0.0]),
        key_directory: Some(vec![1, 1, 0, 1, 3072, 0, 1, 32617]),
        ..GeoTags::default()
    };
    raster.geo = Some(geo.clone());
    let lt = dir.path().join("left.tif");
    write_raster_tiff(&lt, &raster).unwrap();

    let out = dir.path().join("disp.tif");
    let png = dir.path().join("disp.png");
    let res = infer(&lt, &r, &out, &["--preview", s(&png), "--threads", "1"]);
    let stdout = String::from_utf8_lossy(&res.stdout);
    assert!(
        res.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&res.stderr)
    );
    assert!(stdout.contains("Mpx/s"), "no timing in {stdout}");

    let disp = read_disparity(&out).unwrap();
    assert_eq!((disp.width, disp.height), (W as usize, H as usize));
    assert!(
        disp.data.iter().all(|&v| v == FIXTURE_DISP),
        "values {:?}",
        &disp.data[..4]
    );
    let back = read_raster(&out).unwrap();
    assert_eq!(back.geo.as_ref(), Some(&geo));

    let preview = image::open(&png).unwrap();
    assert_eq!(preview.width(), W);
    assert!(
        preview.height() > H,
        "preview should carry a legend strip below the image"
    );
}

#[test]
fn infer_json_report_is_one_document() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = write_pair(dir.path(), W, H);
    let out = dir.path().join("disp.tif");
    let res = infer(&l, &r, &out, &["--json"]);
    assert!(
        res.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&res.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_slice(&res.stdout).expect("stdout is one JSON document");
    assert_eq!(v["width"], W);
    assert_eq!(v["height"], H);
    assert!(v["timings"]["infer_ms"].is_number());
}

#[test]
fn missing_input_file() {
    let dir = tempfile::tempdir().unwrap();
    let (l, _) = write_pair(dir.path(), W, H);
    let out = dir.path().join("disp.tif");
    let res = infer(&l, &dir.path().join("nope.png"), &out, &[]);
    assert_one_line_error(&res, "nope.png: No such file");
    assert_no_output(dir.path(), &out);
}

#[test]
fn left_and_right_of_different_sizes() {
    let dir = tempfile::tempdir().unwrap();
    let (l, _) = write_pair(dir.path(), W, H);
    let sub = dir.path().join("small");
    std::fs::create_dir(&sub).unwrap();
    let (_, r) = write_pair(&sub, W - 2, H);
    let out = dir.path().join("disp.tif");
    let res = infer(&l, &r, &out, &[]);
    assert_one_line_error(&res, "size mismatch");
    assert_no_output(dir.path(), &out);
}

#[test]
fn corrupt_tiff_random_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let (_, r) = write_pair(dir.path(), W, H);
    let bad = dir.path().join("bad.tif");
    let bytes: Vec<u8> = (0..4096u32)
        .map(|i| (i.wrapping_mul(2654435761) >> 13) as u8)
        .collect();
    std::fs::write(&bad, bytes).unwrap();
    let out = dir.path().join("disp.tif");
    let res = infer(&bad, &r, &out, &[]);
    assert_one_line_error(&res, "cannot decode");
    assert_no_output(dir.path(), &out);
}

#[test]
fn corrupt_tiff_valid_header_garbage_body() {
    let dir = tempfile::tempdir().unwrap();
    let (_, r) = write_pair(dir.path(), W, H);
    let bad = dir.path().join("bad.tif");
    let mut bytes = b"II*\0\x08\0\0\0".to_vec();
    bytes.extend((0..512u32).map(|i| (i.wrapping_mul(40503) >> 7) as u8));
    std::fs::write(&bad, bytes).unwrap();
    let out = dir.path().join("disp.tif");
    let res = infer(&bad, &r, &out, &[]);
    assert_one_line_error(&res, "bad.tif");
    assert_no_output(dir.path(), &out);
}

#[test]
fn truncated_tiff() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = write_pair(dir.path(), 64, 64);
    let raster = read_raster(&l).unwrap();
    let full = dir.path().join("full.tif");
    write_raster_tiff(&full, &raster).unwrap();
    let bytes = std::fs::read(&full).unwrap();
    let cut = dir.path().join("cut.tif");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let out = dir.path().join("disp.tif");
    let res = infer(&cut, &r, &out, &[]);
    assert_one_line_error(&res, "cut.tif");
    assert_no_output(dir.path(), &out);
}

#[test]
fn unsupported_band_count_grey_alpha_png() {
    let dir = tempfile::tempdir().unwrap();
    let (_, r) = write_pair(dir.path(), W, H);
    let la = image::GrayAlphaImage::from_fn(W, H, |x, _| image::LumaA([(x * 10) as u8, 255]));
    let lp = dir.path().join("la.png");
    la.save(&lp).unwrap();
    let out = dir.path().join("disp.tif");
    let res = infer(&lp, &r, &out, &[]);
    assert_one_line_error(&res, "2 bands");
    assert_no_output(dir.path(), &out);
}

#[test]
fn nan_pixels_in_float_tiff() {
    let dir = tempfile::tempdir().unwrap();
    let (_, r) = write_pair(dir.path(), W, H);
    let mut data: Vec<f32> = (0..W * H).map(|i| (i % 7) as f32 / 7.0).collect();
    data[5] = f32::NAN;
    let lp = dir.path().join("nan.tif");
    let file = std::fs::File::create(&lp).unwrap();
    let mut enc = tiff::encoder::TiffEncoder::new(file).unwrap();
    enc.write_image::<tiff::encoder::colortype::Gray32Float>(W, H, &data)
        .unwrap();
    let out = dir.path().join("disp.tif");
    let res = infer(&lp, &r, &out, &[]);
    assert_one_line_error(&res, "non-finite");
    assert_no_output(dir.path(), &out);
}

#[test]
fn missing_onnxruntime_library() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = write_pair(dir.path(), W, H);
    let out = dir.path().join("disp.tif");
    let res = infer(
        &l,
        &r,
        &out,
        &["--ort-lib", "/nonexistent/libonnxruntime.so"],
    );
    assert_one_line_error(&res, "scripts/setup-ort.sh");
    assert_no_output(dir.path(), &out);
}

/// Some shared library that is certainly not onnxruntime.
fn other_system_library() -> PathBuf {
    let candidates = [
        "/lib/x86_64-linux-gnu/libz.so.1",
        "/usr/lib/x86_64-linux-gnu/libz.so.1",
        "/lib/x86_64-linux-gnu/libm.so.6",
        "/usr/lib/x86_64-linux-gnu/libm.so.6",
        "/lib64/libm.so.6",
        "/usr/lib64/libm.so.6",
        "/lib/aarch64-linux-gnu/libm.so.6",
    ];
    candidates
        .iter()
        .map(PathBuf::from)
        .find(|p| p.is_file())
        .expect("no system shared library found to stand in for a wrong onnxruntime")
}

#[test]
fn wrong_library_is_not_onnxruntime() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = write_pair(dir.path(), W, H);
    let fake = dir.path().join("libonnxruntime.so");
    std::fs::copy(other_system_library(), &fake).unwrap();
    let out = dir.path().join("disp.tif");
    let res = infer(&l, &r, &out, &["--ort-lib", s(&fake)]);
    assert_one_line_error(&res, "not an onnxruntime library");
    assert_no_output(dir.path(), &out);
}

#[test]
fn bogus_library_file_is_not_loadable() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = write_pair(dir.path(), W, H);
    let fake = dir.path().join("libonnxruntime.so");
    std::fs::write(&fake, b"this is not an ELF file").unwrap();
    let out = dir.path().join("disp.tif");
    let res = infer(&l, &r, &out, &["--ort-lib", s(&fake)]);
    assert_one_line_error(&res, "cannot be loaded as a shared library");
    assert_no_output(dir.path(), &out);
}

#[test]
fn model_folder_without_core_onnx() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = write_pair(dir.path(), W, H);
    let model = dir.path().join("model");
    std::fs::create_dir(&model).unwrap();
    std::fs::copy(fixture("shift/model.json"), model.join("model.json")).unwrap();
    let out = dir.path().join("disp.tif");
    let res = infer(&l, &r, &out, &["--model", s(&model)]);
    assert_one_line_error(&res, "core.onnx but the file is missing");
    assert_no_output(dir.path(), &out);
}

/// A copy of the fixture model whose core.onnx is replaced by `bytes`; `fix_sha` keeps model.json
/// consistent so that onnxruntime itself gets to see the file.
fn model_with_core(dir: &Path, bytes: &[u8], fix_sha: bool) -> PathBuf {
    let model = dir.join("model");
    std::fs::create_dir(&model).unwrap();
    std::fs::write(model.join("core.onnx"), bytes).unwrap();
    let text = std::fs::read_to_string(fixture("shift/model.json")).unwrap();
    let mut m: serde_json::Value = serde_json::from_str(&text).unwrap();
    if fix_sha {
        m["core"]["sha256"] = cbem_core::manifest::sha256_hex(bytes).into();
    }
    std::fs::write(model.join("model.json"), serde_json::to_string(&m).unwrap()).unwrap();
    model
}

#[test]
fn model_with_checksum_mismatch() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = write_pair(dir.path(), W, H);
    let model = model_with_core(dir.path(), b"tampered", false);
    let out = dir.path().join("disp.tif");
    let res = infer(&l, &r, &out, &["--model", s(&model)]);
    assert_one_line_error(&res, "does not match model.json");
    assert_no_output(dir.path(), &out);
}

#[test]
fn model_with_corrupt_onnx_graph() {
    // with onnxruntime's Conv the graph goes to onnxruntime as it is; with the runner's kernel
    // (the default) the graph rewrite reads the protobuf first: either error in one line
    for (kernel, message) in [
        ("onnxruntime", "loading core.onnx"),
        ("cbem", "malformed ONNX protobuf"),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let (l, r) = write_pair(dir.path(), W, H);
        let model = model_with_core(
            dir.path(),
            b"\x08\x08garbage that is not a protobuf model",
            true,
        );
        let out = dir.path().join("disp.tif");
        let res = infer(&l, &r, &out, &["--model", s(&model), "--conv3d", kernel]);
        assert_one_line_error(&res, message);
        assert_no_output(dir.path(), &out);
    }
}

#[test]
fn the_conv3d_choice_is_reported_and_a_bad_one_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = write_pair(dir.path(), W, H);
    let out = dir.path().join("disp.tif");
    // the fixture has no 3-D convolution: the graph runs unchanged, the report names the kernel
    let res = infer(&l, &r, &out, &["--json", "--conv3d", "cbem"]);
    assert!(
        res.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&res.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&res.stdout).unwrap();
    assert_eq!(v["conv3d"], "cbem");
    // the default (auto) reports what it resolved to: the project's kernel only with AVX-512
    let res = infer(&l, &r, &dir.path().join("d1.tif"), &["--json"]);
    let v: serde_json::Value = serde_json::from_slice(&res.stdout).unwrap();
    let want = if cbem_conv::wide_kernel() {
        "cbem"
    } else {
        "onnxruntime"
    };
    assert_eq!(v["conv3d"], want);
    let bad = infer(&l, &r, &dir.path().join("d2.tif"), &["--conv3d", "mkl"]);
    assert_one_line_error(&bad, "--conv3d");
}

#[test]
fn dev_profile_reports_the_last_runs_operators_and_leaves_no_trace_behind() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = write_pair(dir.path(), W, H);
    let tmp = dir.path().join("tmp");
    std::fs::create_dir(&tmp).unwrap();
    let trace = dir.path().join("trace.json");
    let (lib, model) = (ort_lib(), fixture("shift"));
    let args = [
        "--ort-lib",
        s(&lib),
        "dev",
        "profile",
        "--model",
        s(&model),
        "--left",
        s(&l),
        "--right",
        s(&r),
        "--size",
        "12",
        "--runs",
        "2",
        "--trace",
        s(&trace),
    ];
    let res = Command::new(env!("CARGO_BIN_EXE_cbem-run"))
        .args(args)
        .env("TMPDIR", &tmp)
        .output()
        .unwrap();
    assert!(
        res.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&res.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&res.stdout).unwrap();
    assert_eq!(v["size"], 12);
    assert_eq!(v["wall_ms"].as_array().map(Vec::len), Some(2));
    assert!(!v["by_op"].as_array().unwrap().is_empty(), "{v}");
    // the trace is kept where asked, and onnxruntime's own file is gone from the temp folder
    // (which may hold onnxruntime's session-id file, .ses)
    assert!(std::fs::metadata(&trace).unwrap().len() > 0);
    let left: Vec<_> = std::fs::read_dir(&tmp)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("profile") || n.ends_with(".json"))
        .collect();
    assert!(left.is_empty(), "left behind: {left:?}");
}

#[test]
fn model_folder_missing() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = write_pair(dir.path(), W, H);
    let out = dir.path().join("disp.tif");
    let missing = dir.path().join("no-model");
    let res = infer(&l, &r, &out, &["--model", s(&missing)]);
    assert_one_line_error(&res, "folder does not exist");
    assert_no_output(dir.path(), &out);
}

#[test]
fn model_with_wrong_inputs_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = write_pair(dir.path(), W, H);
    let out = dir.path().join("disp.tif");
    let model = fixture("badio");
    let res = infer(&l, &r, &out, &["--model", s(&model)]);
    assert_one_line_error(&res, "must have [\"left\", \"right\"]");
    assert_no_output(dir.path(), &out);
}

#[test]
fn unwritable_output_path() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = write_pair(dir.path(), W, H);
    let out = PathBuf::from("/nonexistent-dir/x.tif");
    let res = infer(&l, &r, &out, &[]);
    assert_one_line_error(&res, "does not exist");
    assert!(!out.exists());
}

#[test]
fn lr_fill_runs_the_mirrored_pass_and_keeps_a_consistent_map() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = write_pair(dir.path(), W, H);
    let out = dir.path().join("d.tif");
    let res = infer(&l, &r, &out, &["--lr-fill", "--json"]);
    assert!(
        res.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&res.stderr)
    );
    let doc: serde_json::Value = serde_json::from_slice(&res.stdout).unwrap();
    assert_eq!(doc["post_filter"]["lr_support"], serde_json::json!(true));
    // the fixture has no CBEM graph, so no score weights the votes, and the report says so
    assert_eq!(doc["post_filter"]["score_votes"], serde_json::json!(false));
    // the fixture's constant map is consistent from both sides, so the filter keeps it
    let disp = read_disparity(&out).unwrap();
    assert!(disp.data.iter().all(|&v| v == FIXTURE_DISP));
    let res = infer(
        &l,
        &r,
        &dir.path().join("e.tif"),
        &["--lr-fill", "--wmf-radius", "0"],
    );
    assert_one_line_error(&res, "--lr-fill");
}

#[test]
fn scales_run_the_core_on_upsampled_views_and_fall_back_outside_their_range() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = write_pair(dir.path(), W, H);
    // The fixture answers 2.5 px of whatever grid it sees: on views upsampled by 2 that is
    // 1.25 px of the input.
    let out = dir.path().join("d2.tif");
    let res = infer(&l, &r, &out, &["--scales", "2", "--json"]);
    assert!(
        res.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&res.stderr)
    );
    let doc: serde_json::Value = serde_json::from_slice(&res.stdout).unwrap();
    assert_eq!(doc["scales"], serde_json::json!([2]));
    // the base run's range is the model's / 2
    assert_eq!(doc["range"], serde_json::json!([-4.0, 4.0]));
    let disp = read_disparity(&out).unwrap();
    assert!(disp.data.iter().all(|&v| v == FIXTURE_DISP / 2.0));
    // A fractional scale: 16 x 12 views become 24 x 18, the answer comes back in input pixels
    // through the area mean (1e-6: float32 sums of weights that are multiples of 1/3).
    let out = dir.path().join("d15.tif");
    let res = infer(&l, &r, &out, &["--scales", "1.5", "--json"]);
    let doc: serde_json::Value = serde_json::from_slice(&res.stdout).unwrap();
    assert_eq!(doc["scales"], serde_json::json!([1.5]));
    let lo = doc["range"][0].as_f64().unwrap();
    assert!((lo + 8.0 / 1.5).abs() < 1e-6, "range {}", doc["range"]);
    let disp = read_disparity(&out).unwrap();
    assert_eq!((disp.width, disp.height), (W as usize, H as usize));
    let want = FIXTURE_DISP / 1.5;
    assert!(
        disp.data.iter().all(|&v| (v - want).abs() < 1e-6),
        "{:?}",
        &disp.data[..4]
    );
    // Scale 2 of the fixture's [-8, 8) is [-4, 4), nothing once shrunk by the guard: the
    // candidate never runs and the base answer stays, and the report says so.
    let out = dir.path().join("d12.tif");
    let res = infer(&l, &r, &out, &["--scales", "1,2", "--json"]);
    let doc: serde_json::Value = serde_json::from_slice(&res.stdout).unwrap();
    assert_eq!(doc["scales"], serde_json::json!([1, 2]));
    assert_eq!(doc["fused_tiles"], serde_json::json!(0));
    let disp = read_disparity(&out).unwrap();
    assert!(disp.data.iter().all(|&v| v == FIXTURE_DISP));
    // auto is 1 for a model without CBEM
    let res = infer(&l, &r, &dir.path().join("da.tif"), &["--json"]);
    let doc: serde_json::Value = serde_json::from_slice(&res.stdout).unwrap();
    assert_eq!(doc["scales"], serde_json::json!([1]));
    for bad in ["0", "1,1", "x", "1.3", "0.5"] {
        let out = dir.path().join("bad.tif");
        let res = infer(&l, &r, &out, &["--scales", bad]);
        assert_one_line_error(&res, "--scales");
        assert_no_output(dir.path(), &out);
    }
}

/// The seeded last-stage upscaled pass needs the folder's `core_last.onnx`: asking for it with a
/// model that has none is one line naming the file, and nothing is written; a bad value is a
/// usage error naming the flag.
#[test]
fn seeded_upscaled_pass_needs_its_graph() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = write_pair(dir.path(), W, H);
    let out = dir.path().join("d.tif");
    let res = infer(&l, &r, &out, &["--upscaled-pass", "last"]);
    assert_one_line_error(&res, "core_last.onnx");
    assert_no_output(dir.path(), &out);
    let res = infer(&l, &r, &out, &["--upscaled-pass", "half"]);
    assert!(!res.status.success());
    assert!(String::from_utf8_lossy(&res.stderr).contains("--upscaled-pass"));
    assert_no_output(dir.path(), &out);
}

#[test]
fn bad_post_filter_parameters_are_one_line_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = write_pair(dir.path(), W, H);
    let out = dir.path().join("d.tif");
    let res = infer(&l, &r, &out, &["--wmf-sigma", "0"]);
    assert_one_line_error(&res, "--wmf-sigma");
    assert_no_output(dir.path(), &out);
    let res = infer(&l, &r, &out, &["--wmf-radius", "500"]);
    assert_one_line_error(&res, "--wmf-radius");
    assert_no_output(dir.path(), &out);
}

#[test]
fn usage_error_is_one_line() {
    let res = cbem_run(&["infer", "--left", "a.png"]);
    assert_one_line_error(&res, "--right");
}

/// A `folder`-layout dataset of two pairs with known errors against the fixture's constant 2.5:
/// `a` is exact; `b` has ground truth 4.0 (error 1.5) on its top half and -999 below.
fn write_dataset(root: &Path) {
    for sub in ["left", "right", "disp"] {
        std::fs::create_dir_all(root.join(sub)).unwrap();
    }
    for name in ["a", "b"] {
        let tmp = root.join(format!("tmp-{name}"));
        std::fs::create_dir(&tmp).unwrap();
        let (l, r) = write_pair(&tmp, W, H);
        std::fs::rename(l, root.join("left").join(format!("{name}.png"))).unwrap();
        std::fs::rename(r, root.join("right").join(format!("{name}.png"))).unwrap();
        std::fs::remove_dir(&tmp).unwrap();
        let n = (W * H) as usize;
        let data: Vec<f32> = match name {
            "a" => vec![FIXTURE_DISP; n],
            _ => (0..n)
                .map(|i| if i < n / 2 { 4.0 } else { -999.0 })
                .collect(),
        };
        let gt = cbem_core::plane::Plane {
            width: W as usize,
            height: H as usize,
            data,
        };
        cbem_core::io::tiff::write_disparity_tiff(
            &root.join("disp").join(format!("{name}.tif")),
            &gt,
            None,
        )
        .unwrap();
    }
}

#[test]
fn eval_json_reports_pooled_and_per_image_metrics() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    write_dataset(&data);
    let lib = ort_lib();
    let model = fixture("shift");
    let res = cbem_run(&[
        "eval",
        "--model",
        s(&model),
        "--data",
        s(&data),
        "--format",
        "folder",
        "--ort-lib",
        s(&lib),
        "--json",
    ]);
    assert!(
        res.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&res.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_slice(&res.stdout).expect("stdout is one JSON document");
    let close = |v: &serde_json::Value, want: f64| (v.as_f64().unwrap() - want).abs() < 1e-9;
    let m = &v["metrics"];
    assert_eq!(m["pooled"]["count"], 288);
    assert!(close(&m["pooled"]["epe"], 0.5), "{m}");
    assert!(close(&m["pooled"]["bad1"], 96.0 / 288.0), "{m}");
    assert!(close(&m["pooled"]["d1"], 0.0), "{m}");
    assert!(close(&m["mean_per_image"]["epe"], 0.75), "{m}");
    assert!(close(&v["mean_per_image_bad1"], 0.5), "{v}");
    assert_eq!(m["per_image"][1]["name"], "b");
    assert_eq!(v["pairs"], 2);
    assert!(v["ms_per_pair"].is_number() && v["mpx_per_s"].is_number());
}

#[test]
fn eval_text_report_and_out_dir() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    write_dataset(&data);
    let out = dir.path().join("pred");
    let lib = ort_lib();
    let model = fixture("shift");
    let res = cbem_run(&[
        "eval",
        "--model",
        s(&model),
        "--data",
        s(&data),
        "--format",
        "folder",
        "--ort-lib",
        s(&lib),
        "--out-dir",
        s(&out),
        "--threads",
        "1",
    ]);
    let stdout = String::from_utf8_lossy(&res.stdout);
    assert!(
        res.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&res.stderr)
    );
    for word in [
        "pooled",
        "mean/image",
        "EPE",
        "D1",
        "bad1",
        "ms per pair",
        "Mpx/s",
    ] {
        assert!(stdout.contains(word), "{word:?} missing from {stdout}");
    }
    let disp = read_disparity(&out.join("b.tif")).unwrap();
    assert!(disp.data.iter().all(|&v| v == FIXTURE_DISP));
    assert!(out.join("a.png").is_file());
}

#[test]
fn eval_unknown_format() {
    let dir = tempfile::tempdir().unwrap();
    let model = fixture("shift");
    let res = cbem_run(&[
        "eval",
        "--model",
        s(&model),
        "--data",
        s(dir.path()),
        "--format",
        "kitti",
    ]);
    assert_one_line_error(&res, "possible values: us3d, whu, folder, sceneflow");
}

#[test]
fn eval_empty_dataset() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("left")).unwrap();
    std::fs::create_dir(dir.path().join("right")).unwrap();
    let model = fixture("shift");
    let res = cbem_run(&[
        "eval",
        "--model",
        s(&model),
        "--data",
        s(dir.path()),
        "--format",
        "folder",
    ]);
    assert_one_line_error(&res, "no stereo pairs found");
}

#[test]
fn ort_dylib_path_naming_a_missing_file() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = write_pair(dir.path(), W, H);
    let out = dir.path().join("disp.tif");
    let model = fixture("shift");
    let res = Command::new(env!("CARGO_BIN_EXE_cbem-run"))
        .args([
            "infer",
            "--model",
            s(&model),
            "--left",
            s(&l),
            "--right",
            s(&r),
            "--out",
            s(&out),
        ])
        .env("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so")
        .output()
        .expect("cannot start cbem-run");
    assert_one_line_error(&res, "(from ORT_DYLIB_PATH) does not exist");
    assert_no_output(dir.path(), &out);
}

#[test]
fn default_library_discovery_finds_the_project_copy() {
    // Without --ort-lib and ORT_DYLIB_PATH the binary must find the same library the tests use.
    ort_lib();
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = write_pair(dir.path(), W, H);
    let out = dir.path().join("disp.tif");
    let model = fixture("shift");
    let res = cbem_run(&[
        "infer",
        "--model",
        s(&model),
        "--left",
        s(&l),
        "--right",
        s(&r),
        "--out",
        s(&out),
    ]);
    assert!(
        res.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&res.stderr)
    );
    assert!(
        res.stderr.is_empty(),
        "onnxruntime or the runner wrote to stderr on success"
    );
}
