//! `cbem`: synthesise data, train the core model without ground truth, train CBEM, fine-tune,
//! export to ONNX. Every failure ends as one `error: ...` line on stderr and exit code 1.

mod cmd;
mod errors;
mod values;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "cbem",
    version,
    about = "Unsupervised stereo for VHR satellite pairs: synthesise, train, export"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

// parsed once per process, so the size of the largest variant does not matter
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Cmd {
    /// Generate VHR-like rectified pairs with exact ground truth, in US3D layout.
    Synth(cmd::synth::SynthArgs),
    /// Render labelled pairs with real textures from the left views of a dataset.
    Render(cmd::render::RenderArgs),
    /// Train the core model without ground truth (or, with --stages, the paper's routine).
    Train(cmd::train::TrainArgs),
    /// Fine-tune a cascaded core under a frozen CBEM (step 3 of the paper's routine).
    Finetune(cmd::finetune::FinetuneArgs),
    /// Export a trained run to a model folder (core.onnx, weights, model.json).
    Export(cmd::export::ExportArgs),
    /// Rebuild a model folder's core.onnx from its weights with this version's graph (same
    /// function, faster ops); weights and cbem.onnx stay as they are
    Reemit(cmd::export::ReemitArgs),
    /// Train CBEM (error prediction) on labelled pairs with a trained core run frozen.
    TrainCbem(cmd::cbem::TrainCbemArgs),
    /// AUROC of a CBEM run's score and of the core's raw sigma for |error| > 1 px.
    EvalCbem(cmd::cbem::EvalCbemArgs),
    /// Add cbem.onnx (and its sha256 in model.json) to a model folder exported from the core run
    /// the CBEM run was trained with.
    ExportCbem(cmd::cbem::ExportCbemArgs),
    /// Time training steps and candle inference of the presets.
    Bench(cmd::bench::BenchArgs),
    /// Metrics of a constant-disparity prediction (a reference for a model's figures).
    Baseline(cmd::baseline::BaselineArgs),
}

fn run(cmd: Cmd) -> anyhow::Result<()> {
    match cmd {
        Cmd::Synth(a) => cmd::synth::run(a),
        Cmd::Render(a) => cmd::render::run(a),
        Cmd::Train(a) => cmd::train::run(a),
        Cmd::Finetune(a) => cmd::finetune::run(a),
        Cmd::Export(a) => cmd::export::run(a),
        Cmd::Reemit(a) => cmd::export::reemit(a),
        Cmd::TrainCbem(a) => cmd::cbem::train(a),
        Cmd::EvalCbem(a) => cmd::cbem::eval(a),
        Cmd::ExportCbem(a) => cmd::cbem::export(a),
        Cmd::Bench(a) => cmd::bench::run(a),
        Cmd::Baseline(a) => cmd::baseline::run(a),
    }
}

/// Keeps freed tensor buffers in the heap instead of returning them to the OS: candle allocates
/// and frees many multi-MB buffers per step, and glibc's defaults turn each into fresh page faults
/// (about a tenth of a training step here).
fn tune_malloc() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator thresholds; called before any other thread starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}

fn main() -> ExitCode {
    tune_malloc();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => return cbem_core::cli::clap_exit(e, "cbem"),
    };
    // an interrupted command removes its temporary outputs (docs/DESIGN.md §2.2)
    if let Err(e) = cbem_core::fsutil::remove_temps_on_signals() {
        eprintln!(
            "warning: cannot watch for signals ({e}); an interrupted run may leave temporary files"
        );
    }
    match run(cli.cmd) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", errors::one_line(&e));
            ExitCode::FAILURE
        }
    }
}
