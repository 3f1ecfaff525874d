//! End-to-end tests of tiled, streaming `cbem-run infer` and of `eval --report`, on the committed
//! fixture model: its disparity is the constant 2.5 and its sigma is |left - right| per pixel, so
//! a tiled run must reproduce the per-pixel sigma exactly (any misplaced tile shows), and the
//! disparity reveals the runtime-range shift.

use cbem_core::io::tiff::GeoTags;
use cbem_core::io::tiff::{SampleType, StripWriter};
use cbem_core::io::{read_disparity, read_raster};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 temp path")
}

fn run(args: &[&str]) -> Output {
    let lib = cbem_runner::ort::locate(None)
        .unwrap_or_else(|e| panic!("these tests need onnxruntime: {e}"))
        .path;
    let mut all: Vec<&str> = args.to_vec();
    let lib = lib.to_str().unwrap().to_string();
    all.extend(["--ort-lib", &lib]);
    Command::new(env!("CARGO_BIN_EXE_cbem-run"))
        .args(&all)
        .env_remove("ORT_DYLIB_PATH")
        .output()
        .expect("cannot start cbem-run")
}

fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn one_line_error(out: &Output, phrase: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "stderr: {stderr}");
    let lines: Vec<&str> = stderr.lines().collect();
    assert_eq!(lines.len(), 1, "{stderr}");
    assert!(
        lines[0].starts_with("error: ") && lines[0].contains(phrase),
        "{stderr} lacks {phrase}"
    );
}

fn no_files_but(dir: &Path, keep: &[&Path]) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        assert!(
            keep.contains(&p.as_path()),
            "{} was left behind",
            p.display()
        );
    }
}

/// A 16-bit, 3-band, multi-strip deflate TIFF written by `tiff`'s own encoder, with GeoTIFF tags.
fn write_rgb16(path: &Path, w: u32, h: u32, seed: u32, geo: bool) {
    let data: Vec<u16> = (0..w * h * 3)
        .map(|i| ((i / 3 + seed).wrapping_mul(2654435761) >> 16) as u16)
        .collect();
    let file = std::fs::File::create(path).unwrap();
    let mut enc = tiff::encoder::TiffEncoder::new(file)
        .unwrap()
        .with_compression(tiff::encoder::Compression::Deflate(
            tiff::encoder::DeflateLevel::Fast,
        ));
    let mut img = enc
        .new_image::<tiff::encoder::colortype::RGB16>(w, h)
        .unwrap();
    img.rows_per_strip(7).unwrap();
    if geo {
        img.encoder()
            .write_tag(tiff::tags::Tag::ModelPixelScaleTag, &[0.5f64, 0.5, 0.0][..])
            .unwrap();
        img.encoder()
            .write_tag(
                tiff::tags::Tag::ModelTiepointTag,
                &[0.0f64, 0.0, 0.0, 350000.0, 4000000.0, 0.0][..],
            )
            .unwrap();
    }
    img.write_data(&data).unwrap();
}

fn intensity(path: &Path) -> Vec<f32> {
    read_raster(path).unwrap().intensity(path).unwrap().data
}

#[test]
fn tiled_run_equals_whole_run_and_writes_every_output_with_geotags() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (150u32, 97u32);
    let (l, r) = (dir.path().join("l.tif"), dir.path().join("r.tif"));
    write_rgb16(&l, w, h, 1, true);
    write_rgb16(&r, w, h, 5, false);
    let p = |n: &str| dir.path().join(n);
    let model = fixture("shift");
    let res = run(&[
        "--json",
        "infer",
        "--model",
        s(&model),
        "--left",
        s(&l),
        "--right",
        s(&r),
        "--out",
        s(&p("d.tif")),
        "--score",
        s(&p("s.tif")),
        "--right-out",
        s(&p("rd.tif")),
        "--lr-mask",
        s(&p("m.tif")),
        "--preview",
        s(&p("v.png")),
        "--tile",
        "32",
        "--margin",
        "8",
    ]);
    let v: serde_json::Value = serde_json::from_str(&ok(&res)).unwrap();
    // 5 x 4 tiles, each run twice (left and right reference).
    assert_eq!(v["tiles"], 40);
    assert!(v["peak_rss_mib"].as_f64().unwrap() > 0.0);
    assert!(v["s_per_mpx"].is_number());
    // the breakdown counts every core run, each over at least its interior, within the run's time
    let core = &v["graphs"]["core"];
    assert_eq!(core["runs"], 40);
    let scene_mpx = f64::from(w * h) / 1e6;
    assert!(core["mpx"].as_f64().unwrap() >= 2.0 * scene_mpx);
    let graph_ms = core["ms"].as_f64().unwrap() + v["graphs"]["cbem"]["ms"].as_f64().unwrap();
    assert!(graph_ms <= v["timings"]["infer_ms"].as_f64().unwrap());

    let disp = read_disparity(&p("d.tif")).unwrap();
    assert_eq!((disp.width, disp.height), (w as usize, h as usize));
    assert!(disp.data.iter().all(|&v| v == 2.5));
    let want: Vec<f32> = intensity(&l)
        .iter()
        .zip(intensity(&r))
        .map(|(a, b)| (a - b).abs())
        .collect();
    assert_eq!(
        read_disparity(&p("s.tif")).unwrap().data,
        want,
        "tiled sigma must be pasted in place"
    );
    let rd = read_disparity(&p("rd.tif")).unwrap();
    assert!(
        rd.data.iter().all(|&v| v == -2.5),
        "right disparity has the opposite sign"
    );
    let mask = read_raster(&p("m.tif")).unwrap();
    assert_eq!(mask.bit_depth, 8);
    // x - 2.5 rounds half away from zero, so columns 0, 1 and 2 (-0.5 rounds to -1) look outside
    // the right view and are inconsistent; everything else agrees.
    for (i, &m) in mask.data.iter().enumerate() {
        let x = i % w as usize;
        assert_eq!(m, if x < 3 { 0.0 } else { 1.0 }, "mask at x={x}");
    }
    let geo = read_raster(&l).unwrap().geo.expect("input has geotags");
    for out in ["d.tif", "s.tif", "m.tif"] {
        assert_eq!(
            read_raster(&p(out)).unwrap().geo.as_ref(),
            Some(&geo),
            "{out}"
        );
    }
    // the right disparity belongs to the right view, which has no georeferencing here
    // (tests/hostile.rs case 8 checks a right view with its own)
    assert_eq!(read_raster(&p("rd.tif")).unwrap().geo, None);
    let nodata = {
        let mut dec =
            tiff::decoder::Decoder::new(std::fs::File::open(p("d.tif")).unwrap()).unwrap();
        dec.get_tag(tiff::tags::Tag::GdalNodata)
            .unwrap()
            .into_string()
            .unwrap()
    };
    assert_eq!(nodata.trim_end_matches('\0'), "-999");
    for out in ["d.tif", "s.tif", "rd.tif", "m.tif"] {
        // Tiled outputs whose tiles are the processing tiles.
        let dec = tiff::decoder::Decoder::new(std::fs::File::open(p(out)).unwrap()).unwrap();
        assert_eq!(
            dec.get_chunk_type(),
            tiff::decoder::ChunkType::Tile,
            "{out}"
        );
        assert_eq!(dec.chunk_dimensions(), (32, 32), "{out}");
    }
    assert!(image::open(p("v.png")).unwrap().height() > h);

    // The same scene as one tile gives identical files' contents.
    let res = run(&[
        "infer",
        "--model",
        s(&model),
        "--left",
        s(&l),
        "--right",
        s(&r),
        "--out",
        s(&p("d0.tif")),
        "--score",
        s(&p("s0.tif")),
        "--tile",
        "0",
    ]);
    ok(&res);
    assert_eq!(read_disparity(&p("s0.tif")).unwrap().data, want);
}

#[test]
fn runtime_range_shifts_the_search_and_rejects_wider_ranges() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = (dir.path().join("l.tif"), dir.path().join("r.tif"));
    write_rgb16(&l, 40, 30, 1, false);
    write_rgb16(&r, 40, 30, 2, false);
    let out = dir.path().join("d.tif");
    let model = fixture("shift");
    // The fixture searches [-8, 8); [0, 16) has its centre 8 px higher.
    let res = run(&[
        "--json",
        "infer",
        "--model",
        s(&model),
        "--left",
        s(&l),
        "--right",
        s(&r),
        "--out",
        s(&out),
        "--min-disp",
        "0",
        "--max-disp",
        "16",
    ]);
    let v: serde_json::Value = serde_json::from_str(&ok(&res)).unwrap();
    assert_eq!(v["shift"], 8);
    assert!(read_disparity(&out)
        .unwrap()
        .data
        .iter()
        .all(|&d| d == 10.5));
    std::fs::remove_file(&out).unwrap();
    let res = run(&[
        "infer",
        "--model",
        s(&model),
        "--left",
        s(&l),
        "--right",
        s(&r),
        "--out",
        s(&out),
        "--min-disp",
        "-20",
        "--max-disp",
        "20",
    ]);
    one_line_error(&res, "the model searches at most 16 px");
    no_files_but(dir.path(), &[&l, &r]);
}

#[test]
fn streamed_input_with_nan_names_count_and_place_and_leaves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (20usize, 40usize);
    let l = dir.path().join("l.tif");
    let mut data = vec![0.25f32; w * h];
    for i in [33 * w + 7, 35 * w + 1, 39 * w + 19] {
        data[i] = f32::NAN;
    }
    let mut wr = StripWriter::create(&l, w, h, SampleType::F32, None, None).unwrap();
    wr.push_f32(&data).unwrap();
    wr.finish().unwrap();
    let r = dir.path().join("r.tif");
    write_rgb16(&r, w as u32, h as u32, 3, false);
    let out = dir.path().join("d.tif");
    let res = run(&[
        "infer",
        "--model",
        s(&fixture("shift")),
        "--left",
        s(&l),
        "--right",
        s(&r),
        "--out",
        s(&out),
        "--tile",
        "8",
    ]);
    one_line_error(&res, "3 non-finite pixel value(s), first at (x=7, y=33)");
    no_files_but(dir.path(), &[&l, &r]);
}

#[test]
fn unwritable_secondary_output_fails_before_any_file_is_made() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = (dir.path().join("l.tif"), dir.path().join("r.tif"));
    write_rgb16(&l, 40, 30, 1, false);
    write_rgb16(&r, 40, 30, 2, false);
    let out = dir.path().join("d.tif");
    let res = run(&[
        "infer",
        "--model",
        s(&fixture("shift")),
        "--left",
        s(&l),
        "--right",
        s(&r),
        "--out",
        s(&out),
        "--lr-mask",
        "/nonexistent-dir/m.tif",
    ]);
    one_line_error(&res, "--lr-mask /nonexistent-dir/m.tif: output folder");
    no_files_but(dir.path(), &[&l, &r]);
    let res = run(&[
        "infer",
        "--model",
        s(&fixture("shift")),
        "--left",
        s(&l),
        "--right",
        s(&r),
        "--out",
        s(&out),
        "--score",
        s(&out),
    ]);
    one_line_error(&res, "name the same file");
}

#[test]
fn unsupported_sample_type_is_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let l = dir.path().join("l.tif");
    let file = std::fs::File::create(&l).unwrap();
    let mut enc = tiff::encoder::TiffEncoder::new(file).unwrap();
    enc.write_image::<tiff::encoder::colortype::Gray32>(8, 8, &[7u32; 64])
        .unwrap();
    let r = dir.path().join("r.tif");
    write_rgb16(&r, 8, 8, 1, false);
    let out = dir.path().join("d.tif");
    let res = run(&[
        "infer",
        "--model",
        s(&fixture("shift")),
        "--left",
        s(&l),
        "--right",
        s(&r),
        "--out",
        s(&out),
    ]);
    one_line_error(&res, "32-bit unsigned integer samples");
    no_files_but(dir.path(), &[&l, &r]);
}

#[test]
fn eval_report_has_score_quality_per_image_and_pooled() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    for sub in ["left", "right", "disp"] {
        std::fs::create_dir_all(data.join(sub)).unwrap();
    }
    let (w, h) = (16usize, 12usize);
    for name in ["a", "b"] {
        write_rgb16(
            &data.join("left").join(format!("{name}.tif")),
            w as u32,
            h as u32,
            1,
            false,
        );
        write_rgb16(
            &data.join("right").join(format!("{name}.tif")),
            w as u32,
            h as u32,
            9,
            false,
        );
        // Ground truth 2.5 on the left half (error 0), 6.0 on the right half (error 3.5).
        let gt: Vec<f32> = (0..w * h)
            .map(|i| if i % w < w / 2 { 2.5 } else { 6.0 })
            .collect();
        cbem_core::io::tiff::write_disparity_tiff(
            &data.join("disp").join(format!("{name}.tif")),
            &cbem_core::plane::Plane::new(w, h, gt),
            Some(&GeoTags::default()),
        )
        .unwrap();
    }
    let report = dir.path().join("report.json");
    let res = run(&[
        "eval",
        "--model",
        s(&fixture("shift")),
        "--data",
        s(&data),
        "--format",
        "folder",
        "--report",
        s(&report),
    ]);
    ok(&res);
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(v["metrics"]["per_image"].as_array().unwrap().len(), 2);
    assert!(
        (v["metrics"]["pooled"]["epe"].as_f64().unwrap() - 1.75).abs() < 1e-9,
        "{v}"
    );
    let pooled = &v["score"]["pooled"];
    let auc = pooled["auroc"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&auc), "{pooled}");
    let curve = pooled["sparsification"].as_array().unwrap();
    assert_eq!(curve.len(), 10);
    assert!(
        (curve[9][1].as_f64().unwrap() - 1.75).abs() < 1e-9,
        "k = 100 % is the EPE"
    );
    assert_eq!(v["score"]["per_image"][1]["name"], "b");
}

/// Max and mean absolute difference of two equally sized maps.
fn abs_diff(a: &[f32], b: &[f32]) -> (f32, f64) {
    assert_eq!(a.len(), b.len());
    let (mut max, mut sum) = (0f32, 0f64);
    for (x, y) in a.iter().zip(b) {
        let d = (x - y).abs();
        max = max.max(d);
        sum += f64::from(d);
    }
    (max, sum / a.len() as f64)
}

#[test]
fn scene_stats_make_tiles_agree_with_the_whole_image_on_the_shipped_model() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = cbem_core::synth::domain("city-a").unwrap();
    cfg.size = 512;
    let pair = cbem_core::synth::generate_pair(&cfg, 3, 0);
    let p = |n: &str| dir.path().join(n);
    cbem_core::io::tiff::write_raster_tiff(&p("l.tif"), &pair.left).unwrap();
    cbem_core::io::tiff::write_raster_tiff(&p("r.tif"), &pair.right).unwrap();
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/tiny");
    let (lp, rp) = (p("l.tif"), p("r.tif"));
    let infer = |tag: &str, extra: &[&str]| {
        let (d, rd) = (p(&format!("{tag}.tif")), p(&format!("{tag}-r.tif")));
        let mut args = vec![
            "--threads",
            "2",
            "infer",
            "--model",
            s(&model),
            "--left",
            s(&lp),
            "--right",
            s(&rp),
            "--out",
            s(&d),
            "--right-out",
            s(&rd),
        ];
        args.extend_from_slice(extra);
        let text = ok(&run(&args));
        let read = |f: &Path| read_disparity(f).unwrap().data;
        (text, read(&d), read(&rd))
    };
    let (whole_text, whole, whole_r) = infer("whole", &["--tile", "0"]);
    assert!(
        !whole_text.contains("whole-scene statistics"),
        "{whole_text}"
    );
    // The margin this test's tolerances were measured with (the tiny model's reach is ~60 px).
    let (tiled_text, tiled, tiled_r) = infer("tiled", &["--tile", "256", "--margin", "128"]);
    assert!(
        tiled_text.contains("whole-scene statistics"),
        "{tiled_text}"
    );
    let (_, own, _) = infer(
        "own",
        &["--tile", "256", "--margin", "128", "--scene-stats", "never"],
    );
    let (max, mean) = abs_diff(&whole, &tiled);
    let (rmax, rmean) = abs_diff(&whole_r, &tiled_r);
    let (omax, omean) = abs_diff(&whole, &own);
    eprintln!(
        "512 px, tile 256, margin 128: scene stats max {max:.2e} mean {mean:.2e} (right view max \
         {rmax:.2e} mean {rmean:.2e}); per-tile stats max {omax:.2e} mean {omean:.2e}"
    );
    // Measured (2 threads): max 5.8e-4 / mean 2.1e-5 px left, 3.7e-4 / 2.0e-5 right, against
    // 3.6 / 0.16 px with per-tile statistics. With equal statistics what is left is the part of
    // the receptive field beyond the 128 px margin (a one-pixel change moves the output by
    // 1e-2 px only within ~64-76 px, so the tail is far smaller) and f32 summation order over
    // differently padded windows. 5e-3 / 2e-4 px is about 10x the measurement, and two orders
    // below what per-tile normalisation (or stats not reaching the graph) gives.
    for (what, m, a) in [("left", max, mean), ("right", rmax, rmean)] {
        assert!(m <= 5e-3 && a <= 2e-4, "{what}: max {m} mean {a}");
    }
    assert!(
        omax > 10.0 * max,
        "per-tile statistics should be clearly worse: {omax} vs {max}"
    );
}
