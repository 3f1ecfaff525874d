//! Mapping parsed arguments to the library's jobs, running them and printing their reports.

use super::args::{Cli, Command, EvalArgs, InferArgs, PostArgs};
use super::dev;
use crate::error::{Error, Param, ParamProblem, Result};
use crate::eval::{EvalJob, EvalSummary};
use crate::infer::{InferReport, Job, Settings};
use crate::ort::Conv3dKernel;
use crate::post::WeightedMedian;
use cbem_core::dataset::Format;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// Runs a parsed command line, printing its report on stdout.
pub fn run(cli: Cli) -> Result<()> {
    let threads = resolve_threads(cli.threads)?;
    let ort_lib = cli.ort_lib.as_deref();
    match cli.command {
        Command::Infer(a) => {
            let report = infer(&a, ort_lib, (threads, cli.conv3d), !cli.json)?;
            for w in &report.warnings {
                eprintln!("warning: {w}");
            }
            print_report(&report, cli.json, InferReport::text)
        }
        Command::Eval(a) => {
            let report = eval(&a, ort_lib, (threads, cli.conv3d), !cli.json)?;
            print_report(&report, cli.json, EvalSummary::text)
        }
        Command::Dev(d) => dev::run(&d, ort_lib, threads, cli.conv3d),
    }
}

fn print_report<T: Serialize>(report: &T, json: bool, text: fn(&T) -> String) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(report)?);
    } else {
        print!("{}", text(report));
    }
    Ok(())
}

/// The cores this process may run on.
fn available_cores() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

fn resolve_threads(requested: Option<usize>) -> Result<usize> {
    match requested {
        Some(0) => Err(Error::Param {
            param: Param::Threads,
            problem: ParamProblem::Zero,
        }),
        Some(n) => {
            // more intra-op threads than cores only contend (1000 threads on 2 cores: 34 s
            // instead of 1.3 s for one 256 px pair)
            let cores = available_cores();
            if n > cores {
                eprintln!("warning: --threads {n} capped at the {cores} available core(s)");
                Ok(cores)
            } else {
                Ok(n)
            }
        }
        None => Ok(available_cores()),
    }
}

fn model_dir(arg: Option<&Path>) -> Result<PathBuf> {
    match arg {
        Some(p) => Ok(p.to_path_buf()),
        None => crate::ort::default_model_dir(),
    }
}

impl PostArgs {
    /// The filter parameters, checked.
    pub fn filter(&self) -> Result<WeightedMedian> {
        WeightedMedian {
            radius: self.wmf_radius,
            sigma_rel: self.wmf_sigma,
            lr_support: self.lr_fill,
            score_votes: self.score_votes,
        }
        .validate()
    }
}

/// `cbem-run infer`: maps the arguments to a [`Job`] and runs [`crate::infer::infer`].
pub fn infer(
    a: &InferArgs,
    ort_lib: Option<&Path>,
    (threads, conv3d): (usize, Conv3dKernel),
    progress: bool,
) -> Result<InferReport> {
    let job = Job {
        model: model_dir(a.model.as_deref())?,
        left: a.left.clone(),
        right: a.right.clone(),
        out: a.out.clone(),
        score: a.score.clone(),
        right_out: a.right_out.clone(),
        lr_mask: a.lr_mask.clone(),
        preview: a.preview.clone(),
        settings: Settings {
            range: (a.min_disp, a.max_disp),
            tile: a.tile,
            margin: a.margin,
            scene_stats: a.scene_stats,
            post: a.post.filter()?,
            scales: a.scales.clone(),
            upscaled: a.upscaled_pass,
            progress,
        },
        conv3d,
    };
    crate::infer::infer(&job, ort_lib, threads)
}

/// `cbem-run eval`: maps the arguments to an [`EvalJob`] and runs [`crate::eval::eval`].
pub fn eval(
    a: &EvalArgs,
    ort_lib: Option<&Path>,
    (threads, conv3d): (usize, Conv3dKernel),
    progress: bool,
) -> Result<EvalSummary> {
    let format: Format = a.format.format();
    let post = a.post.filter()?;
    let job = EvalJob {
        model: model_dir(a.model.as_deref())?,
        data: a.data.clone(),
        format,
        format_name: a.format.name(),
        out_dir: a.out_dir.clone(),
        range: (a.dmin, a.dmax),
        report: a.report.clone(),
        scales: a.scales.clone(),
        upscaled: a.upscaled_pass,
        post,
        progress,
        lr_baseline: a.lr_baseline,
        conv3d,
    };
    crate::eval::eval(&job, ort_lib, threads)
}
