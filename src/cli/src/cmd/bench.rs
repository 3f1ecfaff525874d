//! `cbem bench`: training-step, per-layer and candle inference timings of the presets.

use crate::values::PresetArg;
use anyhow::Result;
use cbem_train::bench;
use clap::Args;

/// Arguments of `cbem bench`.
#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Presets to time (comma-separated).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "tiny")]
    presets: Vec<PresetArg>,
    /// Training crop side.
    #[arg(long, default_value_t = 128)]
    crop: usize,
    /// Training batch size.
    #[arg(long, default_value_t = 4)]
    batch: usize,
    /// Timed repetitions (after one warm-up).
    #[arg(long, default_value_t = 5)]
    iters: usize,
    /// Also time candle inference at these sides (comma-separated, e.g. 512,1024).
    #[arg(long, value_delimiter = ',')]
    infer: Option<Vec<usize>>,
    /// Also time every convolution shape of each preset, project kernels vs candle built-in.
    #[arg(long)]
    layers: bool,
}

fn layer_table(p: &str, a: &BenchArgs) -> Result<()> {
    println!("| layer | input | weight | stride | GFLOP | fwd ms | fwd+bwd ms | candle fwd ms | candle fwd+bwd ms | fwd+bwd speed-up |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for r in bench::layer_table(p, a.crop, a.batch, a.iters)? {
        println!(
            "| {} | {:?} | {:?} | {} | {:.3} | {:.2} | {:.2} | {:.2} | {:.2} | {:.1}x |",
            r.layer,
            r.input,
            r.weight,
            r.stride,
            r.gflop,
            r.fwd_ms,
            r.fwd_bwd_ms,
            r.candle_fwd_ms,
            r.candle_fwd_bwd_ms,
            r.candle_fwd_bwd_ms / r.fwd_bwd_ms
        );
    }
    Ok(())
}

/// Runs `cbem bench`.
pub fn run(a: BenchArgs) -> Result<()> {
    let backend = if cbem_nn::ops::candle_convs() {
        "candle built-in (CBEM_CONV=candle)"
    } else {
        "cbem-kernels"
    };
    println!(
        "threads: {}, convolutions: {backend}",
        candle_core::utils::get_num_threads()
    );
    for preset in &a.presets {
        let p = preset.name();
        let t = bench::train_step(p, a.crop, a.batch, a.iters)?;
        println!(
            "train step {p:>6} crop {} batch {}: step {:.3}s (forward {:.3}s, backward {:.3}s, adam {:.3}s) medians of {}",
            a.crop, a.batch, t.step, t.forward, t.backward, t.optim, a.iters
        );
        if a.layers {
            layer_table(p, &a)?;
        }
        for &side in a.infer.iter().flatten() {
            let (secs, rss) = bench::inference(p, side, a.iters.min(3))?;
            println!(
                "candle inference {p:>6} {side}x{side}: {secs:.3}s, peak RSS so far {:.0} MiB",
                rss.unwrap_or(f64::NAN)
            );
        }
    }
    Ok(())
}
