//! `cbem-run` entry point: every failure ends as one `error: ...` line on stderr and exit code 1.

use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    let cli = match cbem_runner::cli::Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => return cbem_core::cli::clap_exit(e, "cbem-run"),
    };
    // an interrupted run removes its temporary outputs (docs/DESIGN.md §2.2)
    if let Err(e) = cbem_core::fsutil::remove_temps_on_signals() {
        eprintln!(
            "warning: cannot watch for signals ({e}); an interrupted run may leave temporary files"
        );
    }
    match cbem_runner::cli::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", cbem_runner::cli::message(&e));
            ExitCode::FAILURE
        }
    }
}
