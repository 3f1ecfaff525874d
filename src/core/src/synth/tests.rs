//! The generator's properties: determinism, disparity signs and range, that warping by the
//! ground truth reconstructs the left view, occlusions, domains, and the written layout.

use super::config::{domain, SynthConfig, DOMAINS};
use super::render::generate_pair;
use super::writer::write_us3d;
use crate::contract::INVALID_DISP;
use crate::dataset::format::Format;
use crate::dataset::list::list_pairs;
use crate::dataset::sample::load_sample;
use crate::plane::Plane;
use crate::raster::Raster;
use std::path::Path;

fn small(name: &str) -> SynthConfig {
    SynthConfig {
        size: 128,
        ..domain(name).unwrap()
    }
}

fn intensity(r: &Raster) -> Plane {
    r.intensity(Path::new("synth")).unwrap()
}

/// Mean |left(x) - right(x - shift(x))| over the mask, right sampled with linear
/// interpolation along x; pixels whose sample leaves the image are skipped.
fn warp_mae(
    l: &Plane,
    r: &Plane,
    shift: impl Fn(usize) -> f32,
    mask: impl Fn(usize) -> bool,
) -> f64 {
    let (mut s, mut n) = (0.0f64, 0usize);
    for y in 0..l.height {
        for x in 0..l.width {
            let i = y * l.width + x;
            if !mask(i) {
                continue;
            }
            let xr = x as f32 - shift(i);
            if xr < 0.0 || xr > (l.width - 1) as f32 {
                continue;
            }
            let x0 = xr.floor() as usize;
            let x1 = (x0 + 1).min(l.width - 1);
            let f = xr - x0 as f32;
            let v = r.get(x0, y) * (1.0 - f) + r.get(x1, y) * f;
            s += (l.data[i] - v).abs() as f64;
            n += 1;
        }
    }
    assert!(n > 100);
    s / n as f64
}

fn check_warp(cfg: &SynthConfig, seed: u64, idx: usize, standardise: bool) -> (f64, f64, f64) {
    let p = generate_pair(cfg, seed, idx);
    let (mut l, mut r) = (intensity(&p.left), intensity(&p.right));
    if standardise {
        for pl in [&mut l, &mut r] {
            let n = pl.data.len() as f32;
            let m = pl.data.iter().sum::<f32>() / n;
            let sd = (pl.data.iter().map(|v| (v - m) * (v - m)).sum::<f32>() / n).sqrt();
            pl.data.iter_mut().for_each(|v| *v = (*v - m) / sd);
        }
    }
    let d = &p.disp.data;
    let ok = |i: usize| d[i] != INVALID_DISP && !p.occluded[i];
    let gt = warp_mae(&l, &r, |i| d[i], ok);
    let zero = warp_mae(&l, &r, |_| 0.0, ok);
    let neg = warp_mae(&l, &r, |i| -d[i], ok);
    eprintln!("warp MAE seed {seed} pair {idx}: gt {gt:.4} zero {zero:.4} -d {neg:.4}");
    (gt, zero, neg)
}

#[test]
fn deterministic() {
    let cfg = small("city-a");
    let a = generate_pair(&cfg, 42, 3);
    let b = generate_pair(&cfg, 42, 3);
    assert_eq!(a.left, b.left);
    assert_eq!(a.right, b.right);
    assert_eq!(
        a.disp.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        b.disp.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    );
    assert_eq!(a.occluded, b.occluded);
    let c = generate_pair(&cfg, 42, 4);
    assert_ne!(a.left, c.left);
    let d = generate_pair(&cfg, 43, 3);
    assert_ne!(a.left, d.left);
}

#[test]
fn disparity_signs_range_and_validity() {
    for name in DOMAINS {
        let cfg = small(name);
        for idx in 0..4 {
            let p = generate_pair(&cfg, 7, idx);
            let v: Vec<f32> = p
                .disp
                .data
                .iter()
                .copied()
                .filter(|&d| d != INVALID_DISP)
                .collect();
            assert!(
                v.len() > p.disp.data.len() / 2,
                "{name}/{idx}: too few valid pixels"
            );
            assert!(v
                .iter()
                .all(|d| d.is_finite() && d.abs() <= cfg.max_abs_disp));
            let neg = v.iter().filter(|&&d| d < -0.5).count();
            let pos = v.iter().filter(|&&d| d > 0.5).count();
            assert!(neg > 0 && pos > 0, "{name}/{idx}: neg {neg} pos {pos}");
            // -999 exactly where the match leaves the right image.
            for (i, &d) in p.disp.data.iter().enumerate() {
                if d == INVALID_DISP {
                    assert!(!p.occluded[i]);
                } else {
                    let xr = (i % cfg.size) as f32 - d;
                    assert!(xr >= 0.0 && xr <= (cfg.size - 1) as f32);
                }
            }
            assert!(p
                .left
                .data
                .iter()
                .chain(&p.right.data)
                .all(|&v| (0.0..=255.0).contains(&v) && v.fract() == 0.0));
        }
    }
}

#[test]
fn warping_by_ground_truth_reconstructs_left() {
    // Without radiometric differences the check is strict.
    let plain = SynthConfig {
        right_gain: (1.0, 1.0),
        right_offset: (0.0, 0.0),
        right_gamma: (1.0, 1.0),
        ..small("city-a")
    };
    for idx in 0..3 {
        let (gt, zero, neg) = check_warp(&plain, 11, idx, false);
        assert!(
            gt < zero / 3.0 && gt < neg / 3.0,
            "pair {idx}: gt {gt} zero {zero} neg {neg}"
        );
    }
    // With the domains' radiometry, after per-image standardisation.
    for name in DOMAINS {
        let (gt, zero, neg) = check_warp(&small(name), 5, 0, true);
        assert!(
            gt < zero / 2.0 && gt < neg / 2.0,
            "{name}: gt {gt} zero {zero} neg {neg}"
        );
    }
}

#[test]
fn occlusion_exists_with_buildings() {
    let cfg = small("city-a");
    let p = generate_pair(&cfg, 1, 0);
    let occ = p.occluded.iter().filter(|&&o| o).count();
    assert!(occ > 20, "occluded pixels: {occ}");
    assert!(occ < p.occluded.len() / 4, "occluded pixels: {occ}");
    // No buildings, no trees, flat terrain: only cars (1.5 m) can hide anything.
    let empty = SynthConfig {
        building_density: 0.0,
        tree_density: 0.0,
        terrain_amplitude: 0.0,
        ..cfg
    };
    let p = generate_pair(&empty, 1, 0);
    let occ_empty = p.occluded.iter().filter(|&&o| o).count();
    assert!(occ_empty * 4 < occ, "empty {occ_empty} vs buildings {occ}");
}

#[test]
fn domains_differ_and_serde_roundtrip() {
    let a = domain("city-a").unwrap();
    let b = domain("city-b").unwrap();
    assert_ne!(a.sun_azimuth_deg, b.sun_azimuth_deg);
    assert!(b.building_density < a.building_density && b.building_height.1 > a.building_height.1);
    assert!(domain("nowhere").is_none());
    assert_eq!(SynthConfig::default(), a);
    let j = serde_json::to_string(&b).unwrap();
    assert_eq!(serde_json::from_str::<SynthConfig>(&j).unwrap(), b);
    // Missing fields take the defaults.
    let partial: SynthConfig = serde_json::from_str(r#"{"size": 64}"#).unwrap();
    assert_eq!(partial.size, 64);
    assert_eq!(partial.gsd, a.gsd);
    // city-b is panchromatic-looking: equal bands.
    let p = generate_pair(&small("city-b"), 2, 0);
    assert!(p.right.data.chunks(3).all(|c| c[0] == c[1] && c[1] == c[2]));
}

#[test]
fn write_us3d_is_listed_and_loads() {
    let t = tempfile::tempdir().unwrap();
    let cfg = SynthConfig {
        size: 64,
        ..domain("city-a").unwrap()
    };
    let written = write_us3d(t.path(), &cfg, 9, 2, "SYN").unwrap();
    let listed = list_pairs(t.path(), Format::Us3d).unwrap();
    assert_eq!(written, listed);
    assert_eq!(listed[0].name, "SYN_9_000");
    let s = load_sample(&listed[1]).unwrap();
    let p = generate_pair(&cfg, 9, 1);
    assert_eq!(
        s.disp
            .as_ref()
            .unwrap()
            .data
            .iter()
            .map(|v| v.to_bits())
            .collect::<Vec<_>>(),
        p.disp.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    );
    assert_eq!(s.left, intensity(&p.left));
    let j: serde_json::Value =
        serde_json::from_slice(&std::fs::read(t.path().join("synth.json")).unwrap()).unwrap();
    assert_eq!(j["seed"], 9);
    assert_eq!(j["pairs"].as_array().unwrap().len(), 2);
    assert!(j["pairs"][0]["disp_min"].as_f64().unwrap() < 0.0);
    assert!(j["pairs"][0]["disp_max"].as_f64().unwrap() > 0.0);
    assert_eq!(j["config"]["size"], 64);
    assert!(t.path().join("SYN_9_preview.png").is_file());
    assert!(write_us3d(t.path(), &cfg, 9, 0, "SYN").is_err());
}

/// Timing probe, run explicitly: `cargo test --release -- --ignored synth_timing --nocapture`.
#[test]
#[ignore]
fn synth_timing() {
    for size in [256usize, 1024] {
        for name in DOMAINS {
            let cfg = SynthConfig {
                size,
                ..domain(name).unwrap()
            };
            let t = std::time::Instant::now();
            let reps = if size == 256 { 5 } else { 1 };
            for i in 0..reps {
                std::hint::black_box(generate_pair(&cfg, 1, i));
            }
            println!(
                "{name} {size}x{size}: {:.3} s/pair",
                t.elapsed().as_secs_f64() / reps as f64
            );
        }
    }
}
