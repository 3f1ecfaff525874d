//! The weighted-median post-filter's two select strategies side by side in one process:
//! `cargo bench -p cbem-runner --bench median [-- SIDE]` (default 1024).
//!
//! One synthetic city-c pair (`cbem synth --domain city-c --seed 9001`, pair 0): its left view is
//! the guide and its ground truth plus a seeded ±0.5 px ripple is the map to filter (a stand-in for
//! a network's output with the same edges). The runner's default filter (radius 7), 2 threads,
//! one candidate (`--scales 1`) and two (the fused default); one warm-up, then 3 runs of each
//! strategy alternately. Prints medians, their ratio and how many pixels the strategies disagree
//! on (0 expected: they differ only in the summation order of the weights).

use cbem_core::metrics::median;
use cbem_core::plane::Plane;
use cbem_core::synth::{domain, generate_pair};
use cbem_runner::post::median::{plane_std, weighted_median_select, Select};
use cbem_runner::post::WeightedMedian;
use std::path::Path;
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let side: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(1024);
    let mut cfg = domain("city-c").expect("city-c is a synth domain");
    cfg.size = side;
    let pair = generate_pair(&cfg, 9001, 0);
    let guide = pair.left.intensity(Path::new("synthetic left"))?;
    let ripple = |i: usize| 0.5 * ((i as f32 * 0.618_034).fract() * 2.0 - 1.0);
    let noisy = |shift: f32| {
        let d = pair.disp.data.iter().enumerate();
        Plane::new(side, side, d.map(|(i, v)| v + ripple(i) + shift).collect())
    };
    let (a, b) = (noisy(0.0), noisy(0.25));
    let std = plane_std(&guide);
    let p = WeightedMedian::DEFAULT;
    let all = (0, side, 0, side);
    println!(
        "{side}x{side}, radius {}, 2 threads, medians of 3 after a warm-up",
        p.radius
    );
    println!("| candidates | quickselect | histogram | ratio | differing pixels |");
    println!("|---|---|---|---|---|");
    let one: Vec<(&Plane, Option<&[f32]>)> = vec![(&a, None)];
    let two: Vec<(&Plane, Option<&[f32]>)> = vec![(&a, None), (&b, None)];
    for cands in [one, two] {
        let (mut tq, mut th) = (Vec::new(), Vec::new());
        let (mut oq, mut oh) = (None, None);
        for i in 0..4 {
            for (sel, times, out) in [
                (Select::Quick, &mut tq, &mut oq),
                (Select::Histogram, &mut th, &mut oh),
            ] {
                let t = Instant::now();
                let o = weighted_median_select(&cands, &guide, p, std, 2, all, sel);
                if i > 0 {
                    times.push(t.elapsed().as_secs_f64());
                }
                *out = Some(o);
            }
        }
        let (q, h) = (oq.expect("ran"), oh.expect("ran"));
        let differ = q.data.iter().zip(&h.data).filter(|(x, y)| x != y).count();
        let (mq, mh) = (median(tq), median(th));
        println!(
            "| {} | {mq:.3} s | {mh:.3} s | {:.2} | {differ} |",
            cands.len(),
            mh / mq
        );
    }
    Ok(())
}
