//! Training end to end on tiny synthetic data: a run stopped at a checkpoint and resumed ends
//! bit-identical to an uninterrupted run (same steps, optimizer state and random streams), and the
//! trained weights export and load in the runner.

use cbem_core::synth::{domain, write_us3d};
use cbem_nn::config::ModelConfig;
use cbem_tests::weights;
use cbem_train::config::TrainConfig;
use cbem_train::core_training::{train, RunConfig, TrainOptions};
use std::path::Path;

fn run_config(data: &Path) -> RunConfig {
    let mut tc = TrainConfig::preset("tiny").unwrap();
    tc.crop = 64;
    tc.batch = 1;
    tc.steps = 4;
    tc.steps_per_epoch = 2;
    tc.warmup = 1;
    RunConfig {
        model: ModelConfig::preset("tiny").unwrap(),
        train: tc,
        data: data.to_path_buf(),
        format: "us3d".into(),
    }
}

#[test]
fn stopped_and_resumed_run_equals_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    std::fs::create_dir_all(&data).unwrap();
    let mut cfg = domain("city-a").unwrap();
    cfg.size = 96;
    write_us3d(&data, &cfg, 3, 3, "SYN").unwrap();
    let rc = run_config(&data);

    let a = tmp.path().join("a");
    let sa = train(
        &rc,
        &TrainOptions {
            out: a.clone(),
            resume: false,
            progress: false,
            stop_at: None,
        },
    )
    .unwrap();
    assert!(sa.finished);
    assert_eq!(sa.steps_done, 4);

    let b = tmp.path().join("b");
    let first = train(
        &rc,
        &TrainOptions {
            out: b.clone(),
            resume: false,
            progress: false,
            stop_at: Some(2),
        },
    )
    .unwrap();
    assert!(!first.finished);
    assert_eq!(first.steps_done, 2);
    // a fresh start into a folder that holds a run is refused
    assert!(train(
        &rc,
        &TrainOptions {
            out: b.clone(),
            resume: false,
            progress: false,
            stop_at: None
        }
    )
    .is_err());
    let second = train(
        &rc,
        &TrainOptions {
            out: b.clone(),
            resume: true,
            progress: false,
            stop_at: None,
        },
    )
    .unwrap();
    assert!(second.finished);

    let (wa, wb) = (weights(&sa.weights), weights(&second.weights));
    assert_eq!(wa.len(), wb.len());
    for ((na, va), (nb, vb)) in wa.iter().zip(&wb) {
        assert_eq!(na, nb);
        assert_eq!(va, vb, "{na} differs after resume");
    }
    // the log holds each step once
    let log = std::fs::read_to_string(b.join("log.jsonl")).unwrap();
    let train_lines = log.lines().filter(|l| l.contains("\"train\"")).count();
    assert_eq!(train_lines, 4);
    assert!(b.join("curves.png").is_file());

    // the trained run exports to a model folder the runner reads
    let model = tmp.path().join("model");
    let m = cbem_train::export::export_run(&b, &model, "tiny").unwrap();
    m.verify(&model).unwrap();
}
