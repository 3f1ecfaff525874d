//! `cbem`: synthesise data, train the core model without ground truth, export it to ONNX.

use anyhow::{bail, Context, Result};
use cbem_core::data::dataset::{list_pairs, load_sample, Format};
use cbem_core::data::synth::{domain as synth_domain, write_us3d};
use cbem_core::metrics::{DispStats, EvalReport};
use cbem_nn::config::{ModelConfig, TrainConfig};
use cbem_train::cbem::{CbemConfig, CbemRunConfig, CbemTrainConfig};
use cbem_train::finetune::{FinetuneConfig, FinetuneRunConfig};
use cbem_train::train::{RunConfig, TrainOptions};
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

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
    Synth {
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// Number of pairs.
        #[arg(long, default_value_t = 16)]
        pairs: usize,
        /// Width and height of each pair.
        #[arg(long, default_value_t = 256)]
        size: usize,
        /// Seed; the same seed gives the same pairs.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Scene domain: city-a (training default), city-b (another sensor, sun and city: CBEM's
        /// labelled domain) or city-c (unseen by training, for evaluation).
        #[arg(long, default_value = "city-a")]
        domain: String,
        /// Largest |disparity| in pixels.
        #[arg(long)]
        max_disp: Option<f32>,
    },
    /// Train the core model without ground truth.
    Train {
        /// Training data folder.
        #[arg(long)]
        data: PathBuf,
        /// Layout of the data folder: us3d, whu, folder or sceneflow.
        #[arg(long, default_value = "us3d")]
        format: String,
        /// Model and schedule preset: tiny, tiny3, small, paper, small1 or paper1.
        #[arg(long, default_value = "small")]
        preset: String,
        /// Run folder (config, checkpoints, log, curves, weights).
        #[arg(long)]
        out: PathBuf,
        /// Continue the run in --out from its newest checkpoint.
        #[arg(long)]
        resume: bool,
        /// Override the preset's number of steps.
        #[arg(long)]
        steps: Option<usize>,
        /// Override the steps per epoch (validation + checkpoint interval).
        #[arg(long)]
        epoch_steps: Option<usize>,
        /// Override the crop size.
        #[arg(long)]
        crop: Option<usize>,
        /// Override the batch size.
        #[arg(long)]
        batch: Option<usize>,
        /// Override the peak learning rate.
        #[arg(long)]
        lr: Option<f64>,
        /// Override the seed.
        #[arg(long)]
        seed: Option<u64>,
        /// Override the disparity range [-dmax, dmax) (multiple of 8).
        #[arg(long)]
        dmax: Option<f32>,
        /// Stop at the first checkpoint once this many steps are done (continue with --resume).
        #[arg(long)]
        stop_after: Option<usize>,
        /// Add the full-resolution refinement of this width after the last stage (a new run
        /// only; with --init from a core without it, the refinement starts as the identity).
        #[arg(long)]
        full_refine: Option<usize>,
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
        /// Start from the weights of this run (e.g. a supervised pretraining).
        #[arg(long)]
        init: Option<PathBuf>,
        /// Run the paper's routine instead of the core alone: any in-order subset of
        /// core,cbem,finetune. --out is then the routine's folder (core/, cbem/, finetune/ inside);
        /// each step resumes where it stopped and finished steps are skipped.
        #[arg(long)]
        stages: Option<String>,
        /// Labelled pairs of another domain for the cbem step.
        #[arg(long)]
        labelled: Option<PathBuf>,
        /// Layout of the labelled folder.
        #[arg(long, default_value = "us3d")]
        labelled_format: String,
        /// CBEM preset of the cbem step: tiny or small.
        #[arg(long, default_value = "small")]
        cbem_preset: String,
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
    },
    /// Fine-tune a cascaded core under a frozen CBEM (step 3 of the paper's routine).
    Finetune {
        /// The core's run folder.
        #[arg(long)]
        core: PathBuf,
        /// The CBEM run folder (trained on this core).
        #[arg(long)]
        cbem: PathBuf,
        /// Unlabelled pairs of the target domain (the last tenth validates).
        #[arg(long)]
        data: PathBuf,
        /// Their layout.
        #[arg(long, default_value = "us3d")]
        format: String,
        /// Fine-tuning run folder (loadable as a core run: `cbem export --run` takes it).
        #[arg(long)]
        out: PathBuf,
        /// Continue the run in --out.
        #[arg(long)]
        resume: bool,
        /// Most epochs (stops earlier when the validation loss rises).
        #[arg(long)]
        epochs: Option<usize>,
        /// Steps per epoch.
        #[arg(long)]
        epoch_steps: Option<usize>,
        /// Pixels with a CBEM score below this take part.
        #[arg(long)]
        threshold: Option<f32>,
        /// Learning rate.
        #[arg(long)]
        lr: Option<f64>,
        /// Weight of the unsupervised loss kept alongside (0: self-supervised term only).
        #[arg(long)]
        w_unsup: Option<f32>,
        /// Seed of the crops and augmentation (the routine uses the core's seed).
        #[arg(long)]
        seed: Option<u64>,
        /// Hide the progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Export a trained run to a model folder (core.onnx, weights, model.json).
    Export {
        /// Run folder written by `cbem train`.
        #[arg(long)]
        run: PathBuf,
        /// Model folder to write.
        #[arg(long)]
        out: PathBuf,
        /// Model name recorded in model.json (default: the preset).
        #[arg(long)]
        name: Option<String>,
    },
    /// Train CBEM (error prediction) on labelled pairs with a trained core run frozen.
    TrainCbem {
        /// The core's run folder (written by `cbem train`).
        #[arg(long)]
        core: PathBuf,
        /// Labelled pairs (with ground truth), ideally of another domain.
        #[arg(long)]
        labelled: PathBuf,
        /// Layout of the labelled folder: us3d, whu, folder or sceneflow.
        #[arg(long, default_value = "us3d")]
        format: String,
        /// CBEM run folder (config, checkpoints, log, cbem.safetensors).
        #[arg(long)]
        out: PathBuf,
        /// CBEM preset: tiny or small.
        #[arg(long, default_value = "tiny")]
        preset: String,
        /// Continue the run in --out from its newest checkpoint.
        #[arg(long)]
        resume: bool,
        /// Override the number of steps.
        #[arg(long)]
        steps: Option<usize>,
        /// Override the steps between checkpoints.
        #[arg(long)]
        epoch_steps: Option<usize>,
        /// Override the crop side.
        #[arg(long)]
        crop: Option<usize>,
        /// Override the batch size.
        #[arg(long)]
        batch: Option<usize>,
        /// Override the learning rate.
        #[arg(long)]
        lr: Option<f64>,
        /// Override the seed.
        #[arg(long)]
        seed: Option<u64>,
        /// Stop at the first checkpoint once this many steps are done (continue with --resume).
        #[arg(long)]
        stop_after: Option<usize>,
    },
    /// AUROC of a CBEM run's score and of the core's raw sigma for |error| > 1 px.
    EvalCbem {
        /// The CBEM run folder (its config names the core run).
        #[arg(long)]
        cbem: PathBuf,
        /// Another core run than the one CBEM was trained with.
        #[arg(long)]
        core: Option<PathBuf>,
        /// Labelled pairs to evaluate on.
        #[arg(long)]
        data: PathBuf,
        /// Layout: us3d, whu, folder or sceneflow.
        #[arg(long, default_value = "us3d")]
        format: String,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Add cbem.onnx (and its sha256 in model.json) to a model folder exported from the core run
    /// the CBEM run was trained with.
    ExportCbem {
        /// The CBEM run folder.
        #[arg(long)]
        run: PathBuf,
        /// The existing model folder (holding core.onnx and model.json).
        #[arg(long)]
        core_model: PathBuf,
    },
    /// Time training steps and candle inference of the presets.
    Bench {
        /// Presets to time (comma-separated).
        #[arg(long, default_value = "tiny")]
        presets: String,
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
        #[arg(long)]
        infer: Option<String>,
        /// Also time every convolution shape of each preset, project kernels vs candle built-in.
        #[arg(long)]
        layers: bool,
    },
    /// Metrics of a constant-disparity prediction (a reference for a model's figures).
    Baseline {
        /// Data folder with ground truth.
        #[arg(long)]
        data: PathBuf,
        /// Layout: us3d, whu, folder or sceneflow.
        #[arg(long, default_value = "us3d")]
        format: String,
        /// The constant disparity predicted everywhere.
        #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
        value: f32,
        /// Evaluated range [-dmax, dmax).
        #[arg(long, default_value_t = 1e9)]
        dmax: f32,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Synth {
            out,
            pairs,
            size,
            seed,
            domain,
            max_disp,
        } => {
            let mut cfg = synth_domain(&domain).with_context(|| {
                format!("unknown domain {domain:?} (expected city-a, city-b or city-c)")
            })?;
            cfg.size = size;
            if let Some(m) = max_disp {
                cfg.max_abs_disp = m;
            }
            if pairs == 0 || size < 32 {
                bail!("need --pairs >= 1 and --size >= 32");
            }
            std::fs::create_dir_all(&out)
                .with_context(|| format!("cannot create {}", out.display()))?;
            let t = Instant::now();
            let written = write_us3d(&out, &cfg, seed, pairs, "SYN")?;
            println!(
                "wrote {} pairs of {size}x{size} ({domain}) to {} in {:.1}s",
                written.len(),
                out.display(),
                t.elapsed().as_secs_f64()
            );
        }
        Cmd::Train {
            data,
            format,
            preset,
            out,
            resume,
            steps,
            epoch_steps,
            crop,
            batch,
            lr,
            seed,
            dmax,
            stop_after,
            full_refine,
            w_smooth,
            w_census,
            loss_levels,
            full_res_from,
            occlusion_from,
            quiet,
            supervised,
            init,
            stages,
            labelled,
            labelled_format,
            cbem_preset,
            cbem_steps,
            ft_epochs,
            ft_epoch_steps,
            ft_threshold,
            export,
        } => {
            let mut rc = if resume && out.join(cbem_train::train::files::CONFIG).is_file() {
                RunConfig::load(&out)?
            } else {
                let mut model = ModelConfig::preset(&preset)?;
                if let Some(d) = dmax {
                    model.dmax = d;
                }
                let mut train = TrainConfig::preset(&preset)?;
                if full_refine.is_some() {
                    model.full_refine = full_refine;
                    // the refined output is one more stage
                    train.loss.cover_outputs(model.stages + 1);
                }
                model.validate()?;
                RunConfig {
                    model,
                    train,
                    data: data.clone(),
                    format: format.clone(),
                }
            };
            let tc = &mut rc.train;
            if let Some(v) = steps {
                tc.steps = v;
            }
            if let Some(v) = epoch_steps {
                tc.steps_per_epoch = v.max(1);
            }
            if let Some(v) = crop {
                tc.crop = v;
            }
            if let Some(v) = batch {
                tc.batch = v.max(1);
            }
            if let Some(v) = lr {
                tc.lr = v;
            }
            if let Some(v) = seed {
                tc.seed = v;
            }
            if let Some(v) = w_smooth {
                tc.loss.w_sm = v;
            }
            if let Some(v) = w_census {
                tc.loss.w_census = v;
            }
            if let Some(v) = loss_levels {
                tc.loss.levels = v;
            }
            if full_res_from.is_some() {
                tc.loss.full_res_from = full_res_from;
            }
            if let Some(v) = occlusion_from {
                tc.loss.occlusion_from = v;
            }
            if supervised {
                tc.supervised = true;
            }
            if init.is_some() {
                tc.init_from = init;
            }
            // a bad data folder must not leave a run folder behind
            list_pairs(&rc.data, rc.format.parse::<Format>()?)?;
            let created = !out.exists();
            std::fs::create_dir_all(&out)
                .with_context(|| format!("cannot create {}", out.display()))?;
            if let Some(stages) = stages {
                let stages = cbem_train::routine::parse_stages(&stages)?;
                let cbem_rc = labelled.map(|l| -> Result<CbemRunConfig> {
                    let mut train = CbemTrainConfig::preset(&cbem_preset);
                    if let Some(v) = cbem_steps {
                        train.steps = v;
                    }
                    Ok(CbemRunConfig {
                        cbem: CbemConfig::preset(&cbem_preset)?,
                        train,
                        core: out.join("core"),
                        labelled: l,
                        format: labelled_format.clone(),
                    })
                });
                let mut ft = FinetuneConfig {
                    seed: rc.train.seed,
                    ..FinetuneConfig::default()
                };
                if let Some(v) = ft_epochs {
                    ft.max_epochs = v;
                }
                if let Some(v) = ft_epoch_steps {
                    ft.steps_per_epoch = v.max(1);
                }
                if let Some(v) = ft_threshold {
                    ft.threshold = v;
                }
                let argv: Vec<String> = std::env::args().collect();
                let prov = serde_json::json!({"command": argv.join(" "), "threads": candle_core::utils::get_num_threads()});
                let core_dir = out.join("core");
                std::fs::create_dir_all(&core_dir)?;
                if !core_dir.join("provenance.json").is_file() {
                    cbem_core::fsutil::write_atomic(
                        &core_dir.join("provenance.json"),
                        prov.to_string().as_bytes(),
                    )?;
                }
                let t = Instant::now();
                let r = cbem_train::routine::Routine {
                    out: out.clone(),
                    stages,
                    name: rc.model.preset.clone(),
                    core: rc,
                    cbem: cbem_rc.transpose()?,
                    finetune: ft,
                    export: export.clone(),
                    progress: !quiet,
                };
                let m = cbem_train::routine::run(&r)?;
                println!(
                    "routine done in {:.1}s (this session){}",
                    t.elapsed().as_secs_f64(),
                    m.map(|m| format!(
                        "; exported {} to {}",
                        m.name,
                        export.unwrap_or_default().display()
                    ))
                    .unwrap_or_default()
                );
                return Ok(());
            }
            let argv: Vec<String> = std::env::args().collect();
            let this = serde_json::json!({"command": argv.join(" "), "threads": candle_core::utils::get_num_threads()});
            // a resume keeps the command that started the run and appends its own
            let prov_path = out.join("provenance.json");
            let prev: Option<serde_json::Value> = if resume {
                std::fs::read_to_string(&prov_path)
                    .ok()
                    .and_then(|t| serde_json::from_str(&t).ok())
            } else {
                None
            };
            let prov = match prev {
                Some(mut p) if p.is_object() => {
                    let done = cbem_train::train::steps_done(&out).unwrap_or(0);
                    let entry = serde_json::json!({"command": this["command"], "threads": this["threads"], "from_step": done});
                    match p.get_mut("resumed").and_then(|r| r.as_array_mut()) {
                        Some(list) => list.push(entry),
                        None => p["resumed"] = serde_json::json!([entry]),
                    }
                    p
                }
                _ => this,
            };
            cbem_core::fsutil::write_atomic(&prov_path, prov.to_string().as_bytes())?;
            let t = Instant::now();
            let opts = TrainOptions {
                out: out.clone(),
                resume,
                progress: !quiet,
                stop_at: stop_after,
            };
            let sum = match cbem_train::train::train(&rc, &opts) {
                Ok(s) => s,
                Err(e) => {
                    // a run that failed before its first checkpoint (an undecodable pair, say)
                    // leaves nothing behind
                    if created && !out.join(cbem_train::train::files::LATEST).exists() {
                        let _ = std::fs::remove_dir_all(&out);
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
        }
        Cmd::Finetune {
            core,
            cbem: cbem_run,
            data,
            format,
            out,
            resume,
            epochs,
            epoch_steps,
            threshold,
            lr,
            w_unsup,
            seed,
            quiet,
        } => {
            format.parse::<Format>()?;
            let rc = if resume && out.join(cbem_train::train::files::CONFIG).is_file() {
                serde_json::from_str(&std::fs::read_to_string(
                    out.join(cbem_train::train::files::CONFIG),
                )?)?
            } else {
                let mut ft = FinetuneConfig::default();
                if let Some(v) = epochs {
                    ft.max_epochs = v;
                }
                if let Some(v) = epoch_steps {
                    ft.steps_per_epoch = v.max(1);
                }
                if let Some(v) = threshold {
                    ft.threshold = v;
                }
                if let Some(v) = lr {
                    ft.lr = v;
                }
                if let Some(v) = w_unsup {
                    ft.w_unsup = v;
                }
                if let Some(v) = seed {
                    ft.seed = v;
                }
                FinetuneRunConfig::new(&core, &cbem_run, &data, &format, ft)?
            };
            let t = Instant::now();
            let s = cbem_train::finetune::finetune(
                &rc,
                &cbem_train::finetune::FinetuneOptions {
                    out: out.clone(),
                    resume,
                    progress: !quiet,
                    stop_at: None,
                },
            )?;
            println!(
                "fine-tuned {} steps in {:.1}s; kept epoch {} = step {} (validation self-supervised loss by epoch: {})",
                s.steps_done,
                t.elapsed().as_secs_f64(),
                s.best_epoch,
                s.best_epoch * rc.finetune.steps_per_epoch,
                s.val_history.iter().map(|v| format!("{v:.4}")).collect::<Vec<_>>().join(", ")
            );
        }
        Cmd::Export { run, out, name } => {
            let rc = RunConfig::load(&run)?;
            let name = name.unwrap_or(rc.model.preset.clone());
            let m = cbem_train::exporter::export_run(&run, &out, &name)?;
            println!(
                "exported {} to {} (core.onnx sha256 {})",
                m.name,
                out.display(),
                &m.core.sha256[..16]
            );
        }
        Cmd::TrainCbem {
            core,
            labelled,
            format,
            out,
            preset,
            resume,
            steps,
            epoch_steps,
            crop,
            batch,
            lr,
            seed,
            stop_after,
        } => {
            let cfg_path = out.join(cbem_train::train::files::CONFIG);
            let mut rc: CbemRunConfig = if resume && cfg_path.is_file() {
                serde_json::from_str(&std::fs::read_to_string(&cfg_path)?)
                    .with_context(|| format!("{}", cfg_path.display()))?
            } else {
                CbemRunConfig {
                    cbem: CbemConfig::preset(&preset)?,
                    train: CbemTrainConfig::preset(&preset),
                    core,
                    labelled,
                    format: format.clone(),
                }
            };
            let tc = &mut rc.train;
            if let Some(v) = steps {
                tc.steps = v;
            }
            if let Some(v) = epoch_steps {
                tc.steps_per_epoch = v.max(1);
            }
            if let Some(v) = crop {
                tc.crop = v;
            }
            if let Some(v) = batch {
                tc.batch = v.max(1);
            }
            if let Some(v) = lr {
                tc.lr = v;
            }
            if let Some(v) = seed {
                tc.seed = v;
            }
            rc.format.parse::<Format>()?;
            let t = Instant::now();
            let opts = cbem_train::cbem::CbemTrainOptions {
                out: out.clone(),
                resume,
                stop_at: stop_after,
            };
            let sum = cbem_train::cbem::train_cbem(&rc, &opts)?;
            println!(
                "{}: {}/{} steps in {:.1}s, recent loss {:.4}; weights {}",
                if sum.finished {
                    "finished"
                } else {
                    "stopped (continue with --resume)"
                },
                sum.steps_done,
                rc.train.steps,
                t.elapsed().as_secs_f64(),
                sum.last_loss,
                sum.weights.display()
            );
        }
        Cmd::EvalCbem {
            cbem: run,
            core,
            data,
            format,
            json,
        } => {
            let (rc, _, model) = cbem_train::cbem::load_cbem_run(&run)?;
            let core_run = core.unwrap_or(rc.core.clone());
            let (_, _, core_model) = cbem_train::train::load_run(&core_run)?;
            let samples = cbem_train::cbem::load_labelled(&data, format.parse()?)?;
            let ev = cbem_train::cbem::evaluate(&core_model, &model, &samples)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&ev)?);
            } else {
                let f = |v: Option<f64>| v.map_or("n/a".to_string(), |v| format!("{v:.4}"));
                println!(
                    "{} pairs of {}: core bad1 {:.2}%, AUROC CBEM {}, AUROC sigma {}",
                    ev.pairs,
                    data.display(),
                    100.0 * ev.bad1,
                    f(ev.auroc_cbem),
                    f(ev.auroc_sigma)
                );
            }
        }
        Cmd::ExportCbem { run, core_model } => {
            let m = cbem_train::cbem::export_cbem(&run, &core_model)?;
            let e = m.cbem.as_ref().expect("set by export_cbem");
            println!(
                "added {} to {} (sha256 {})",
                e.file,
                core_model.display(),
                &e.sha256[..16]
            );
        }
        Cmd::Bench {
            presets,
            crop,
            batch,
            iters,
            infer,
            layers,
        } => {
            let backend = if cbem_nn::ops::candle_convs() {
                "candle built-in (CBEM_CONV=candle)"
            } else {
                "cbem-kernels"
            };
            println!(
                "threads: {}, convolutions: {backend}",
                candle_core::utils::get_num_threads()
            );
            for p in presets.split(',') {
                let t = cbem_train::bench::train_step(p, crop, batch, iters)?;
                println!(
                    "train step {p:>6} crop {crop} batch {batch}: step {:.3}s (forward {:.3}s, backward {:.3}s, adam {:.3}s) medians of {iters}",
                    t.step, t.forward, t.backward, t.optim
                );
                if layers {
                    println!("| layer | input | weight | stride | GFLOP | fwd ms | fwd+bwd ms | candle fwd ms | candle fwd+bwd ms | fwd+bwd speed-up |");
                    println!("|---|---|---|---|---|---|---|---|---|---|");
                    for r in cbem_train::bench::layer_table(p, crop, batch, iters)? {
                        println!(
                            "| {} | {:?} | {:?} | {} | {:.3} | {:.2} | {:.2} | {:.2} | {:.2} | {:.1}x |",
                            r.layer, r.input, r.weight, r.stride, r.gflop, r.fwd_ms, r.fwd_bwd_ms,
                            r.candle_fwd_ms, r.candle_fwd_bwd_ms, r.candle_fwd_bwd_ms / r.fwd_bwd_ms
                        );
                    }
                }
                if let Some(sides) = &infer {
                    for s in sides.split(',') {
                        let side: usize = s
                            .trim()
                            .parse()
                            .with_context(|| format!("bad side {s:?}"))?;
                        let (secs, rss) = cbem_train::bench::inference(p, side, iters.min(3))?;
                        println!("candle inference {p:>6} {side}x{side}: {secs:.3}s, peak RSS so far {:.0} MiB", rss.unwrap_or(f64::NAN));
                    }
                }
            }
        }
        Cmd::Baseline {
            data,
            format,
            value,
            dmax,
            json,
        } => {
            let format: Format = format.parse()?;
            let mut report = EvalReport::default();
            for p in list_pairs(&data, format)? {
                let s = load_sample(&p)?;
                let gt = s
                    .disp
                    .with_context(|| format!("{}: no ground truth", p.name))?;
                let pred = vec![value; gt.data.len()];
                let mut st = DispStats::default();
                st.accumulate(&pred, &gt.data, -dmax, dmax);
                report.pooled.merge(&st);
                report.per_image.push((p.name.clone(), st));
            }
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                println!("constant disparity {value} on {}:", data.display());
                print!("{}", report.table());
            }
        }
    }
    Ok(())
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
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // one line: the error and those of its causes that it does not already spell out
            let mut msg = e.to_string();
            for cause in e.chain().skip(1) {
                let c = cause.to_string();
                if !msg.contains(&c) {
                    msg = format!("{msg}: {c}");
                }
            }
            let msg = msg.replace('\n', " ");
            eprintln!("error: {msg}");
            ExitCode::FAILURE
        }
    }
}
