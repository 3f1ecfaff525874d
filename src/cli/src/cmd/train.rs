//! `cbem train`: the core alone, or with `--stages` the paper's routine.

use crate::cmd::schedule::{Fields, ScheduleArgs};
use crate::values::{CbemPresetArg, FormatArg, PresetArg, StageArg};
use anyhow::{bail, Context, Result};
use cbem_core::dataset::list_pairs;
use cbem_nn::cbem::CbemConfig;
use cbem_nn::config::ModelConfig;
use cbem_train::cbem_training::{CbemRunConfig, CbemTrainConfig};
use cbem_train::config::TrainConfig;
use cbem_train::core_training::{self, RunConfig, TrainOptions};
use cbem_train::finetune::FinetuneConfig;
use cbem_train::routine::{self, Routine, Stage};
use cbem_train::run::files;
use clap::Args;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Arguments of `cbem train`.
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Training data folder.
    #[arg(long)]
    data: PathBuf,
    /// Layout of the data folder.
    #[arg(long, value_enum, default_value_t = FormatArg::Us3d)]
    format: FormatArg,
    /// Model and schedule preset.
    #[arg(long, value_enum, default_value_t = PresetArg::Small)]
    preset: PresetArg,
    /// Run folder (config, checkpoints, log, curves, weights).
    #[arg(long)]
    out: PathBuf,
    /// Continue the run in --out from its newest checkpoint.
    #[arg(long)]
    resume: bool,
    #[command(flatten)]
    schedule: ScheduleArgs,
    /// Override the disparity range [-dmax, dmax) (multiple of 8).
    #[arg(long)]
    dmax: Option<f32>,
    /// Add the full-resolution refinement of this width after the last stage (a new run
    /// only; with --init from a core without it, the refinement starts as the identity).
    #[arg(long)]
    full_refine: Option<usize>,
    /// Radius per refinement stage (coarse to fine, e.g. 0,1) of the neighbourhood whose
    /// minimum and maximum widen the stage's search range (a new run only; docs/DESIGN.md §3).
    #[arg(long, value_delimiter = ',', value_name = "R2,R3")]
    range_pool: Option<Vec<usize>>,
    /// Override the smoothness weight of the unsupervised loss.
    #[arg(long)]
    w_smooth: Option<f32>,
    /// Override the census weight of the unsupervised loss (0 turns the term off).
    #[arg(long)]
    w_census: Option<f32>,
    /// Override the pyramid factors of the appearance term, e.g. 1 or 1,2,4,8.
    #[arg(long, value_delimiter = ',')]
    loss_levels: Option<Vec<usize>>,
    /// Step from which the appearance term uses full resolution only.
    #[arg(long)]
    full_res_from: Option<usize>,
    /// Override the step from which the forward-backward occlusion mask applies (0 for a run
    /// started with --init from a trained core).
    #[arg(long)]
    occlusion_from: Option<usize>,
    /// Hide the progress bar.
    #[arg(long)]
    quiet: bool,
    /// Supervised pretraining (smooth L1 against the ground truth of every pair, e.g.
    /// SceneFlow with --format sceneflow) instead of the unsupervised loss.
    #[arg(long)]
    supervised: bool,
    /// Start from the weights of this run folder (e.g. a supervised pretraining) or of an
    /// exported model folder such as models/default.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Largest random vertical offset (px) of each right view in training (real pairs keep
    /// about 2.5 px of vertical parallax).
    #[arg(long)]
    vshift: Option<f32>,
    /// Add this weight times a supervised term (smooth L1 against the ground truth) on the
    /// crops whose pair has ground truth: unlabelled real pairs trained together with labelled
    /// synthetic ones in one folder.
    #[arg(long, value_parser = parse_weight)]
    w_gt: Option<f32>,
    /// Run the paper's routine instead of the core alone: any in-order subset of
    /// pretrain,core,cbem,finetune. --out is then the routine's folder (pretrain/, core/, cbem/,
    /// finetune/ inside); each step resumes where it stopped and finished steps are skipped.
    #[arg(long, value_enum, value_delimiter = ',')]
    stages: Option<Vec<StageArg>>,
    /// Labelled pairs (e.g. `cbem synth` output) for the pretrain step, which trains with
    /// --supervised from --init, and from whose weights the core step then starts.
    #[arg(long)]
    pretrain_data: Option<PathBuf>,
    /// Layout of the pretraining folder.
    #[arg(long, value_enum, default_value_t = FormatArg::Us3d)]
    pretrain_format: FormatArg,
    /// Steps of the pretrain step (default: those of the core step).
    #[arg(long)]
    pretrain_steps: Option<usize>,
    /// Labelled pairs of another domain for the cbem step.
    #[arg(long)]
    labelled: Option<PathBuf>,
    /// Layout of the labelled folder.
    #[arg(long, value_enum, default_value_t = FormatArg::Us3d)]
    labelled_format: FormatArg,
    /// CBEM preset of the cbem step.
    #[arg(long, value_enum, default_value_t = CbemPresetArg::Small)]
    cbem_preset: CbemPresetArg,
    /// The cbem step's CBEM also takes the left-right distance (see `cbem train-cbem`).
    #[arg(long)]
    cbem_lr_input: bool,
    /// Override the CBEM steps.
    #[arg(long)]
    cbem_steps: Option<usize>,
    /// Most fine-tuning epochs.
    #[arg(long)]
    ft_epochs: Option<usize>,
    /// Override the fine-tuning steps per epoch.
    #[arg(long)]
    ft_epoch_steps: Option<usize>,
    /// CBEM score threshold of the fine-tuning mask.
    #[arg(long)]
    ft_threshold: Option<f32>,
    /// After the routine, export the result (with cbem.onnx) to this model folder.
    #[arg(long)]
    export: Option<PathBuf>,
}

/// The run's configuration: the saved one on resume, else the preset's with `--dmax` and
/// `--full-refine`; then the schedule overrides.
fn run_config(a: &TrainArgs) -> Result<RunConfig> {
    let mut rc = if a.resume && a.out.join(files::CONFIG).is_file() {
        RunConfig::load(&a.out)?
    } else {
        let mut model = ModelConfig::preset(a.preset.name())?;
        if let Some(d) = a.dmax {
            model.dmax = d;
        }
        let mut train = TrainConfig::preset(a.preset.name())?;
        if let Some(r) = &a.range_pool {
            if r.len() != model.refine.len() {
                bail!(
                    "range pool needs {} value(s), one per refinement stage, got {}",
                    model.refine.len(),
                    r.len()
                );
            }
            for (st, &k) in model.refine.iter_mut().zip(r) {
                st.range_pool = k;
            }
        }
        if a.full_refine.is_some() {
            model.full_refine = a.full_refine;
            // the refined output is one more stage
            train.loss.cover_outputs(model.stages + 1);
        }
        model.validate()?;
        RunConfig {
            model,
            train,
            data: a.data.clone(),
            format: a.format.name(),
        }
    };
    override_schedule(&mut rc.train, a);
    Ok(rc)
}

fn override_schedule(tc: &mut TrainConfig, a: &TrainArgs) {
    a.schedule.apply(Fields {
        steps: &mut tc.steps,
        steps_per_epoch: &mut tc.steps_per_epoch,
        crop: &mut tc.crop,
        batch: &mut tc.batch,
        lr: &mut tc.lr,
        seed: &mut tc.seed,
    });
    if let Some(v) = a.w_smooth {
        tc.loss.w_sm = v;
    }
    if let Some(v) = a.w_census {
        tc.loss.w_census = v;
    }
    if let Some(v) = &a.loss_levels {
        tc.loss.levels = v.clone();
    }
    if a.full_res_from.is_some() {
        tc.loss.full_res_from = a.full_res_from;
    }
    if let Some(v) = a.occlusion_from {
        tc.loss.occlusion_from = v;
    }
    if a.supervised {
        tc.supervised = true;
    }
    if a.init.is_some() {
        tc.init_from = a.init.clone();
    }
    if let Some(v) = a.vshift {
        tc.vshift = v.max(0.0);
    }
    if let Some(v) = a.w_gt {
        tc.w_gt = v;
    }
}

/// A loss weight: finite and not negative.
fn parse_weight(s: &str) -> std::result::Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(v),
        _ => Err(format!("expected a weight >= 0, got {s:?}")),
    }
}

/// This process's command line and thread count, for a run's provenance.
fn this_command() -> serde_json::Value {
    let argv: Vec<String> = std::env::args().collect();
    serde_json::json!({"command": argv.join(" "), "threads": candle_core::utils::get_num_threads()})
}

/// Writes the run's provenance: the command that started it, and on resume its own appended to
/// `resumed` with the step it resumed from.
fn write_provenance(out: &Path, resume: bool) -> Result<()> {
    let this = this_command();
    let path = out.join(files::PROVENANCE);
    let prev: Option<serde_json::Value> = resume
        .then(|| std::fs::read_to_string(&path).ok())
        .flatten()
        .and_then(|t| serde_json::from_str(&t).ok());
    let prov = match prev {
        Some(mut p) if p.is_object() => {
            let done = core_training::steps_done(out).unwrap_or(0);
            let entry = serde_json::json!({"command": this["command"], "threads": this["threads"], "from_step": done});
            match p.get_mut("resumed").and_then(|r| r.as_array_mut()) {
                Some(list) => list.push(entry),
                None => p["resumed"] = serde_json::json!([entry]),
            }
            p
        }
        _ => this,
    };
    cbem_core::fsutil::write_atomic(&path, prov.to_string().as_bytes())?;
    Ok(())
}

/// The pretrain step's configuration: the core's with supervision on the labelled pairs.
fn pretrain_config(a: &TrainArgs, rc: &RunConfig) -> Option<RunConfig> {
    let data = a.pretrain_data.clone()?;
    let mut pre = rc.clone();
    pre.data = data;
    pre.format = a.pretrain_format.name();
    pre.train.supervised = true;
    // the pretraining is supervised on every pair already
    pre.train.w_gt = 0.0;
    if let Some(n) = a.pretrain_steps {
        pre.train.steps = n;
    }
    Some(pre)
}

/// The routine's steps in the folder `--out`.
fn run_routine(a: &TrainArgs, rc: RunConfig, stages: Vec<Stage>) -> Result<()> {
    let cbem = match &a.labelled {
        Some(l) => {
            let mut train = CbemTrainConfig::preset(a.cbem_preset.name());
            if let Some(v) = a.cbem_steps {
                train.steps = v;
            }
            Some(CbemRunConfig {
                cbem: CbemConfig {
                    lr_input: a.cbem_lr_input,
                    ..CbemConfig::preset(a.cbem_preset.name())?
                },
                train,
                core: a.out.join("core"),
                labelled: l.clone(),
                format: a.labelled_format.name(),
            })
        }
        None => None,
    };
    let mut ft = FinetuneConfig {
        seed: rc.train.seed,
        ..FinetuneConfig::default()
    };
    if let Some(v) = a.ft_epochs {
        ft.max_epochs = v;
    }
    if let Some(v) = a.ft_epoch_steps {
        ft.steps_per_epoch = v.max(1);
    }
    if let Some(v) = a.ft_threshold {
        ft.threshold = v;
    }
    let core_dir = a.out.join("core");
    std::fs::create_dir_all(&core_dir)
        .with_context(|| format!("cannot create {}", core_dir.display()))?;
    if !core_dir.join(files::PROVENANCE).is_file() {
        cbem_core::fsutil::write_atomic(
            &core_dir.join(files::PROVENANCE),
            this_command().to_string().as_bytes(),
        )?;
    }
    let t = Instant::now();
    let r = Routine {
        out: a.out.clone(),
        pretrain: pretrain_config(a, &rc),
        stages,
        name: rc.model.preset.clone(),
        core: rc,
        cbem,
        finetune: ft,
        export: a.export.clone(),
        progress: !a.quiet,
    };
    let m = routine::run(&r)?;
    let exported = m
        .map(|m| {
            format!(
                "; exported {} to {}",
                m.name,
                r.export.unwrap_or_default().display()
            )
        })
        .unwrap_or_default();
    println!(
        "routine done in {:.1}s (this session){exported}",
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

/// Runs `cbem train`.
pub fn run(a: TrainArgs) -> Result<()> {
    let rc = run_config(&a)?;
    let stages: Option<Vec<Stage>> = a
        .stages
        .as_ref()
        .map(|s| s.iter().map(|s| s.stage()).collect());
    // a bad data folder or step list must not leave a run folder behind
    if let Some(s) = &stages {
        routine::check_stages(s)?;
    }
    list_pairs(&rc.data, rc.format.parse()?)?;
    if let Some(p) = &a.pretrain_data {
        list_pairs(p, a.pretrain_format.format())?;
    }
    let created = !a.out.exists();
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    if let Some(stages) = stages {
        return run_routine(&a, rc, stages);
    }
    write_provenance(&a.out, a.resume)?;
    let t = Instant::now();
    let opts = TrainOptions {
        out: a.out.clone(),
        resume: a.resume,
        progress: !a.quiet,
        stop_at: a.schedule.stop_after,
    };
    let sum = match core_training::train(&rc, &opts) {
        Ok(s) => s,
        Err(e) => {
            // a run that failed before its first checkpoint (an undecodable pair, say) leaves
            // nothing behind
            if created && !a.out.join(files::LATEST).exists() {
                let _ = std::fs::remove_dir_all(&a.out);
            }
            return Err(e.into());
        }
    };
    let state = if sum.finished {
        "finished"
    } else {
        "stopped (continue with --resume)"
    };
    println!(
        "{state}: {}/{} steps, {:.1}s this session, {:.1}s in all; weights {}",
        sum.steps_done,
        rc.train.steps,
        t.elapsed().as_secs_f64(),
        sum.train_secs,
        sum.weights.display()
    );
    Ok(())
}
