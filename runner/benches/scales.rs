//! The runner's two-scale default against the single run, side by side in one process:
//! `cargo bench -p cbem-runner --bench scales [-- MODEL_DIR]` (default `models/default`).
//!
//! One synthetic city-c pair per size (`cbem synth --domain city-c --seed 9001`, pair 0), the
//! runner's default post-filter, 2 threads, one warm-up and then 3 runs of each setting
//! alternately; medians, their ratio, and the EPE of each against the pair's ground truth. Whole
//! images (one tile), so the time is the model's and the filter's, without tiling overhead; peak
//! memory per setting is in `cbem-run --json infer` (`peak_rss_mib`), one process each.

use cbem_core::metrics::{median, DispStats};
use cbem_core::synth::{domain, generate_pair};
use cbem_runner::ort::Engine;
use cbem_runner::post::fusion::{predict, ScaleChoice};
use cbem_runner::post::WeightedMedian;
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
    let fused = ScaleChoice::Auto.resolve(engine.has_cbem());
    let range = engine.range_at(1);
    println!(
        "model {}, 2 threads, default post-filter, medians of 3 after a warm-up",
        dir.display()
    );
    println!(
        "| size | scales 1 | scales {fused:?} | ratio | EPE scales 1 | EPE fused | 2x run used |"
    );
    println!("|---|---|---|---|---|---|---|");
    for side in [256usize, 512] {
        let mut cfg = domain("city-c").expect("city-c is a synth domain");
        cfg.size = side;
        let pair = generate_pair(&cfg, 9001, 0);
        let l = pair.left.intensity(Path::new("synthetic left"))?;
        let r = pair.right.intensity(Path::new("synthetic right"))?;
        let (mut t1, mut t2) = (Vec::new(), Vec::new());
        let (mut e1, mut e2, mut used) = (0.0, 0.0, false);
        for i in 0..4 {
            for (scales, times) in [(&vec![1usize], &mut t1), (&fused, &mut t2)] {
                let a = Instant::now();
                let p = predict(&mut engine, &l, &r, None, scales, post, 2, None)?;
                let t = a.elapsed().as_secs_f64();
                if i > 0 {
                    times.push(t);
                }
                let mut st = DispStats::default();
                st.accumulate(&p.disp.data, &pair.disp.data, range.0, range.1);
                if scales.len() == 1 {
                    e1 = st.epe();
                } else {
                    e2 = st.epe();
                    used = !p.fused.is_empty();
                }
            }
        }
        let (m1, m2) = (median(t1), median(t2));
        println!(
            "| {side}x{side} | {m1:.3} s | {m2:.3} s | {:.2} | {e1:.3} | {e2:.3} | {used} |",
            m2 / m1
        );
    }
    Ok(())
}
