//! The runner's two-scale default against the single run and the previous default (scales 1
//! and 2), side by side in one process: `cargo bench -p cbem-runner --bench scales [--
//! MODEL_DIR]` (default `models/default`).
//!
//! One synthetic city-c pair per size (`cbem synth --domain city-c --seed 9001`, pair 0), the
//! runner's default post-filter, 2 threads, one warm-up and then 3 runs of each setting
//! alternately; medians, their ratios to the single run, and the EPE of each against the pair's
//! ground truth. Whole
//! images (one tile), so the time is the model's and the filter's, without tiling overhead; peak
//! memory per setting is in `cbem-run --json infer` (`peak_rss_mib`), one process each.

use cbem_core::metrics::{median, DispStats};
use cbem_core::synth::{domain, generate_pair};
use cbem_runner::ort::Engine;
use cbem_runner::post::fusion::{predict, ScaleChoice};
use cbem_runner::post::{Scale, WeightedMedian};
use std::path::{Path, PathBuf};
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let dir = std::env::args()
        .skip(1)
        .find(|a| !a.starts_with('-'))
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/default"));
    let lib = cbem_runner::ort::locate(None)?;
    let env = cbem_runner::ort::init(&lib)?;
    let mut engine = Engine::load(&env, &dir, 2)?;
    let mut post = WeightedMedian::DEFAULT;
    post.score_votes &= engine.has_cbem();
    let settings = [
        vec![Scale::ONE],
        ScaleChoice::Auto.resolve(engine.has_cbem()),
        vec![Scale::ONE, Scale::TWO],
    ];
    let range = engine.range_at(1.0);
    println!(
        "model {}, 2 threads, default post-filter, medians of 3 after a warm-up",
        dir.display()
    );
    let names: Vec<String> = settings.iter().map(|s| list(s)).collect();
    println!(
        "| size | scales {0} | scales {1} (default) | scales {2} | ratios to {0} | EPE each | upscaled run used |",
        names[0], names[1], names[2]
    );
    println!("|---|---|---|---|---|---|---|");
    for side in [256usize, 512] {
        let mut cfg = domain("city-c").expect("city-c is a synth domain");
        cfg.size = side;
        let pair = generate_pair(&cfg, 9001, 0);
        let l = pair.left.intensity(Path::new("synthetic left"))?;
        let r = pair.right.intensity(Path::new("synthetic right"))?;
        let mut times = vec![Vec::new(); settings.len()];
        let mut epe = vec![0.0; settings.len()];
        let mut used = vec![false; settings.len()];
        for i in 0..4 {
            for (k, scales) in settings.iter().enumerate() {
                let a = Instant::now();
                let p = predict(&mut engine, &l, &r, None, scales, post, 2, None)?;
                if i > 0 {
                    times[k].push(a.elapsed().as_secs_f64());
                }
                let mut st = DispStats::default();
                st.accumulate(&p.disp.data, &pair.disp.data, range.0, range.1);
                (epe[k], used[k]) = (st.epe(), !p.fused.is_empty());
            }
        }
        let m: Vec<f64> = times.into_iter().map(median).collect();
        println!(
            "| {side}x{side} | {:.3} s | {:.3} s | {:.3} s | {:.2} / {:.2} | {:.3} / {:.3} / {:.3} | {} / {} |",
            m[0], m[1], m[2], m[1] / m[0], m[2] / m[0], epe[0], epe[1], epe[2], used[1], used[2]
        );
    }
    Ok(())
}

fn list(s: &[Scale]) -> String {
    s.iter()
        .map(|f| f.to_string())
        .collect::<Vec<_>>()
        .join(",")
}
