//! The three-step routine end to end on tiny synthetic data (tiny3 core, tiny CBEM): every step
//! writes its run folder, a second call skips finished steps, the fine-tuning stops early by its
//! rule and resumes bit-exactly, and the exported folder carries the fine-tuned core and CBEM.

use cbem_core::manifest::Manifest;
use cbem_core::synth::{domain, write_us3d};
use cbem_nn::cbem::CbemConfig;
use cbem_nn::config::ModelConfig;
use cbem_tests::weights;
use cbem_train::cbem_training::{CbemRunConfig, CbemTrainConfig};
use cbem_train::config::TrainConfig;
use cbem_train::core_training::RunConfig;
use cbem_train::finetune::{finetune, FinetuneConfig, FinetuneOptions, FinetuneRunConfig};
use cbem_train::routine::{run, stage_times, Routine, Stage, ROUTINE_TIMES};
use std::path::Path;

fn data(dir: &Path, dom: &str, seed: u64, pairs: usize) {
    std::fs::create_dir_all(dir).unwrap();
    let mut cfg = domain(dom).unwrap();
    cfg.size = 64;
    write_us3d(dir, &cfg, seed, pairs, "SYN").unwrap();
}

/// A tiny3 core run of 2 steps on 64 px crops of `data`.
fn tiny3_core(data: &Path) -> RunConfig {
    let mut tc = TrainConfig::preset("tiny3").unwrap();
    (tc.crop, tc.batch, tc.steps, tc.steps_per_epoch, tc.warmup) = (64, 1, 2, 2, 1);
    RunConfig {
        model: ModelConfig::preset("tiny3").unwrap(),
        train: tc,
        data: data.to_path_buf(),
        format: "us3d".into(),
    }
}

#[test]
fn routine_runs_skips_finished_steps_and_exports_the_finetuned_core_with_cbem() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let (unl, lab) = (t.join("a"), t.join("b"));
    data(&unl, "city-a", 3, 4);
    data(&lab, "city-b", 4, 2);
    let mut core = tiny3_core(&unl);
    core.train.loss.occlusion_from = 1;
    let cbem = CbemRunConfig {
        cbem: CbemConfig::preset("tiny").unwrap(),
        train: CbemTrainConfig {
            steps: 2,
            steps_per_epoch: 2,
            crop: 32,
            batch: 1,
            ..CbemTrainConfig::preset("tiny")
        },
        core: t.join("unused: the routine sets it"),
        labelled: lab.clone(),
        format: "us3d".into(),
    };
    let ft = FinetuneConfig {
        max_epochs: 3,
        steps_per_epoch: 1,
        crop: 64,
        batch: 1,
        ..FinetuneConfig::default()
    };
    let out = t.join("routine");
    let model = t.join("model");
    let r = Routine {
        out: out.clone(),
        stages: vec![Stage::Core, Stage::Cbem, Stage::Finetune],
        pretrain: None,
        core,
        cbem: Some(cbem),
        finetune: ft.clone(),
        export: Some(model.clone()),
        name: "tiny3".into(),
        progress: false,
    };
    let m = run(&r).unwrap().unwrap();
    for d in [
        "core/model.safetensors",
        "cbem/cbem.safetensors",
        "finetune/model.safetensors",
    ] {
        assert!(out.join(d).is_file(), "{d} missing");
    }
    // the export is the fine-tuned core plus CBEM, checksums valid
    assert!(m.cbem.is_some());
    m.verify(&model).unwrap();
    let shipped = weights(&model.join("core.safetensors"));
    assert_eq!(shipped, weights(&out.join("finetune/model.safetensors")));
    assert!(Manifest::load(&model).unwrap().config["finetune"].is_object());

    // the early-stop rule: the kept epoch is the last before the first rise of the val loss
    let log = std::fs::read_to_string(out.join("finetune/log.jsonl")).unwrap();
    let val: Vec<f64> = log
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["kind"] == "val")
        .map(|v| v["selfsup"].as_f64().unwrap())
        .collect();
    assert!(val.len() >= 2 && val.len() <= 4, "{val:?}");
    let rose = val.windows(2).position(|w| w[1] > w[0]);
    if let Some(i) = rose {
        assert_eq!(val.len(), i + 2, "training went on after a rise: {val:?}");
    }

    // a second call finds every step done and changes nothing
    let before = std::fs::read(out.join("finetune/model.safetensors")).unwrap();
    run(&Routine { export: None, ..r }).unwrap();
    assert_eq!(
        before,
        std::fs::read(out.join("finetune/model.safetensors")).unwrap()
    );

    // fine-tuning stopped after one epoch and resumed ends where an uninterrupted run ends
    let frc =
        FinetuneRunConfig::new(&out.join("core"), &out.join("cbem"), &unl, "us3d", ft).unwrap();
    let opts = |d: &Path, resume, stop_at| FinetuneOptions {
        out: d.to_path_buf(),
        resume,
        progress: false,
        stop_at,
    };
    let full = finetune(&frc, &opts(&t.join("ft_a"), false, None)).unwrap();
    let part = finetune(&frc, &opts(&t.join("ft_b"), false, Some(1))).unwrap();
    if !part.finished {
        let rest = finetune(&frc, &opts(&t.join("ft_b"), true, None)).unwrap();
        assert!(rest.finished);
        assert_eq!(rest.val_history, full.val_history);
    }
    assert_eq!(
        weights(&t.join("ft_a/model.safetensors")),
        weights(&t.join("ft_b/model.safetensors"))
    );
    assert_eq!(
        weights(&t.join("ft_a/model.safetensors")),
        weights(&out.join("finetune/model.safetensors"))
    );
}

#[test]
fn finetune_refuses_a_single_stage_core() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let core = t.join("core");
    cbem_tests::write_untrained_run(&core, "tiny", 1).unwrap();
    let unl = t.join("a");
    data(&unl, "city-a", 3, 2);
    let cbem_run = t.join("cbem");
    let frc =
        FinetuneRunConfig::new(&core, &cbem_run, &unl, "us3d", FinetuneConfig::default()).unwrap();
    let err = finetune(
        &frc,
        &FinetuneOptions {
            out: t.join("ft"),
            resume: false,
            progress: false,
            stop_at: None,
        },
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("cascaded core"), "{err}");
}

/// The pretrain step (docs/DESIGN.md §6.1): supervised on the labelled pairs, the core step then
/// starts from its weights, and `routine.json` records both steps' wall times.
#[test]
fn pretrain_step_trains_supervised_and_seeds_the_core_step() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let (unl, lab) = (t.join("a"), t.join("b"));
    data(&unl, "city-a", 3, 2);
    data(&lab, "city-b", 4, 2);
    let core = tiny3_core(&unl);
    let mut pre = core.clone();
    pre.data = lab;
    pre.train.supervised = true;
    pre.train.steps = 3;
    let out = t.join("routine");
    let r = Routine {
        out: out.clone(),
        stages: vec![Stage::Pretrain, Stage::Core],
        pretrain: None,
        core,
        cbem: None,
        finetune: FinetuneConfig::default(),
        export: None,
        name: "tiny3".into(),
        progress: false,
    };
    // without pretraining data the routine stops before training anything
    let err = run(&r).unwrap_err().to_string();
    assert!(err.contains("pretrain stage needs labelled pairs"), "{err}");
    assert!(!out.join("core").exists());

    let r = Routine {
        pretrain: Some(pre),
        ..r
    };
    run(&r).unwrap();
    let cfg = |d: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(out.join(d).join("config.json")).unwrap())
            .unwrap()
    };
    assert_eq!(cfg("pretrain")["train"]["supervised"], true);
    assert_ne!(cfg("core")["train"]["supervised"], true);
    assert_eq!(
        cfg("core")["train"]["init_from"].as_str().map(Path::new),
        Some(out.join("pretrain").as_path())
    );
    // the supervised log carries the supervised loss, the core's the unsupervised one
    let log = std::fs::read_to_string(out.join("pretrain/log.jsonl")).unwrap();
    assert!(log.contains("\"supervised\""), "{log}");
    let times = stage_times(&out);
    let names: Vec<&str> = times.iter().map(|t| t.stage.as_str()).collect();
    assert_eq!(names, ["pretrain", "core"]);
    assert_eq!((times[0].steps, times[1].steps), (3, 2));
    for t in &times {
        // no kill, no early stop: the logged steps are part of the checkpoint's wall time,
        // which adds the validation passes
        assert!(t.logged_step_secs > 0.0, "{t:?}");
        assert!(t.logged_step_secs <= t.train_secs, "{t:?}");
    }
    let saved: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join(ROUTINE_TIMES)).unwrap()).unwrap();
    assert_eq!(saved["stages"].as_array().unwrap().len(), 2);
}
