//! CBEM end to end: training with the core frozen resumes exactly, `export_cbem` adds a
//! `cbem.onnx` that computes what the trained candle model computes to a model folder whose
//! core stays untouched and still loads in the runner, and refuses a folder of another core; a
//! CBEM with the left-right input trains on a model folder's core and the runner feeds it.

use candle_core::Device;
use cbem_core::contract::files::{CBEM_ONNX, CBEM_WEIGHTS};
use cbem_core::contract::CBEM_INPUTS as INPUTS;
use cbem_core::contract::CBEM_OUTPUT as OUTPUT;
use cbem_core::manifest::{sha256_file, Manifest};
use cbem_nn::cbem::CbemConfig;
use cbem_runner::post::fusion::predict;
use cbem_runner::post::{Scale, WeightedMedian};
use cbem_tests::{abs_diff, run_onnx, textured_pair, write_untrained_run};
use cbem_train::batch::plane_tensor;
use cbem_train::cbem_training::{
    load_cbem_run, train_cbem, CbemRunConfig, CbemTrainConfig, CbemTrainOptions,
};
use cbem_train::core_training::{load_core, load_run};
use cbem_train::export::export_cbem;
use std::path::{Path, PathBuf};

fn run_config(core: &Path, labelled: &Path) -> CbemRunConfig {
    CbemRunConfig {
        cbem: CbemConfig::preset("tiny").unwrap(),
        train: CbemTrainConfig {
            steps: 4,
            steps_per_epoch: 2,
            crop: 40,
            batch: 2,
            ..CbemTrainConfig::preset("tiny")
        },
        core: core.to_path_buf(),
        labelled: labelled.to_path_buf(),
        format: "us3d".into(),
    }
}

/// Under `t`: an untrained tiny core run (`core/`, seed `seed`), its exported model folder
/// (`model/`) and two labelled city-b pairs of 64 px (`labelled/`).
fn tiny_core_and_labels(t: &Path, seed: u64) -> (PathBuf, PathBuf, PathBuf) {
    let (core, model_dir, labelled) = (t.join("core"), t.join("model"), t.join("labelled"));
    write_untrained_run(&core, "tiny", seed).unwrap();
    cbem_train::export::export_run(&core, &model_dir, "tiny").unwrap();
    let mut synth = cbem_core::synth::domain("city-b").unwrap();
    synth.size = 64;
    cbem_core::synth::write_us3d(&labelled, &synth, 1, 2, "SYN").unwrap();
    (core, model_dir, labelled)
}

fn train_lines(run: &Path) -> usize {
    std::fs::read_to_string(run.join("log.jsonl"))
        .unwrap()
        .lines()
        .filter(|l| l.contains("\"train\""))
        .count()
}

#[test]
fn cbem_trains_resumes_exports_and_matches_its_graph() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let (core, model_dir, labelled) = tiny_core_and_labels(t, 7);
    let core_sha = Manifest::load(&model_dir).unwrap().core.sha256;
    let rc = run_config(&core, &labelled);

    let (a, b) = (t.join("cbem_a"), t.join("cbem_b"));
    let opts = |out: &Path, resume, stop_at| CbemTrainOptions {
        out: out.to_path_buf(),
        resume,
        stop_at,
    };
    let sa = train_cbem(&rc, &opts(&a, false, None)).unwrap();
    assert!(sa.finished && sa.steps_done == 4 && sa.last_loss.is_finite());
    let first = train_cbem(&rc, &opts(&b, false, Some(2))).unwrap();
    assert!(!first.finished);
    assert_eq!(first.steps_done, 2);
    // a second fresh run into the same folder is refused
    assert!(train_cbem(&rc, &opts(&b, false, None)).is_err());
    let second = train_cbem(&rc, &opts(&b, true, None)).unwrap();
    assert!(second.finished);
    let wa = candle_core::safetensors::load(a.join(CBEM_WEIGHTS), &Device::Cpu).unwrap();
    let wb = candle_core::safetensors::load(b.join(CBEM_WEIGHTS), &Device::Cpu).unwrap();
    assert_eq!(wa.len(), wb.len());
    assert!(wa.keys().all(|k| k.starts_with("cbem.")));
    for (k, va) in &wa {
        let va: Vec<f32> = va.flatten_all().unwrap().to_vec1().unwrap();
        let vb: Vec<f32> = wb[k].flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(va, vb, "{k} differs after resume");
    }
    assert_eq!(train_lines(&a), 4);
    assert_eq!(train_lines(&b), 4);

    // export into the core's model folder
    let m = export_cbem(&a, &model_dir).unwrap();
    let entry = m.cbem.clone().unwrap();
    assert_eq!(entry.file, CBEM_ONNX);
    assert_eq!(
        entry.sha256,
        sha256_file(&model_dir.join(CBEM_ONNX)).unwrap()
    );
    let reloaded = Manifest::load(&model_dir).unwrap();
    assert_eq!(reloaded.cbem, Some(entry));
    assert_eq!(reloaded.core.sha256, core_sha);
    assert_eq!(reloaded.provenance["cbem"]["output"], OUTPUT);
    let env = cbem_tests::ort_env();
    cbem_runner::ort::Engine::load(env, &model_dir, 1).unwrap();

    // the exported graph computes the trained model's score on the core's outputs
    let (_, _, core_model) = load_run(&core).unwrap();
    let (_, _, cbem_model) = load_cbem_run(&a).unwrap();
    let dev = Device::Cpu;
    let (l, r) = textured_pair(77, 50, 2.0);
    let (l, r) = (
        plane_tensor(&l, &dev).unwrap(),
        plane_tensor(&r, &dev).unwrap(),
    );
    let out = core_model.forward(&l, &r).unwrap();
    let ins = [l, r, out.disp, out.sigma];
    let want: Vec<f32> = cbem_model
        .score(&ins[0], &ins[1], &ins[2], &ins[3], None)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let bytes = std::fs::read(model_dir.join(CBEM_ONNX)).unwrap();
    let feed: Vec<_> = INPUTS.iter().copied().zip(ins.iter()).collect();
    let got = run_onnx(env, &bytes, &feed, &[OUTPUT]).unwrap().remove(0);
    let (max, _) = abs_diff(&want, &got);
    assert!(max <= 1e-5, "exported CBEM differs from candle by {max}");

    // the runner's engine returns CBEM's score (not sigma) for a folder with a CBEM graph: the
    // same as candle's score up to the core's own candle/onnxruntime difference (~1e-5 px)
    let mut engine = cbem_runner::ort::Engine::load(env, &model_dir, 1).unwrap();
    assert!(engine.has_cbem());
    let (pl, pr) = textured_pair(77, 50, 2.0);
    let (_, score) = engine.run(&pl, &pr).unwrap();
    assert!(score.data.iter().all(|&v| v > 0.0 && v < 1.0));
    let (max, _) = abs_diff(&want, &score.data);
    assert!(max <= 1e-3, "engine score differs from candle by {max}");

    // a model folder of another core is refused, and left as it was
    let (other, other_dir) = (t.join("other"), t.join("other_model"));
    write_untrained_run(&other, "tiny", 8).unwrap();
    cbem_train::export::export_run(&other, &other_dir, "tiny").unwrap();
    let err = export_cbem(&a, &other_dir).unwrap_err().to_string();
    assert!(err.contains("differ"), "{err}");
    assert!(!other_dir.join(CBEM_ONNX).exists());
    assert!(Manifest::load(&other_dir).unwrap().cbem.is_none());
}

/// The left-right variant end to end: trained with a model folder (not a run folder) as its
/// core, exported, detected by the runner's engine, fed the right view's disparity, and giving
/// the candle model's score up to the core's own candle/onnxruntime difference (1e-3, as above).
#[test]
fn cbem_with_the_lr_input_trains_on_a_model_folder_and_the_runner_feeds_it() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let (_, model_dir, labelled) = tiny_core_and_labels(t, 9);
    let mut rc = run_config(&model_dir, &labelled);
    rc.cbem.lr_input = true;
    rc.train.steps = 2;
    let a = t.join("cbem_lr");
    let opts = CbemTrainOptions {
        out: a.clone(),
        resume: false,
        stop_at: None,
    };
    assert!(train_cbem(&rc, &opts).unwrap().finished);
    let m = export_cbem(&a, &model_dir).unwrap();
    let inputs = m.provenance["cbem"]["inputs"].as_array().unwrap().len();
    assert_eq!(inputs, INPUTS.len() + 1);

    let env = cbem_tests::ort_env();
    let mut engine = cbem_runner::ort::Engine::load(env, &model_dir, 1).unwrap();
    assert!(engine.cbem_takes_right());
    let (pl, pr) = textured_pair(77, 50, 2.0);
    let (_, score) = engine.run(&pl, &pr).unwrap();

    let (_, _, core_model) = load_core(&model_dir).unwrap();
    let (_, _, cbem_model) = load_cbem_run(&a).unwrap();
    let dev = Device::Cpu;
    let (l, r) = (
        plane_tensor(&pl, &dev).unwrap(),
        plane_tensor(&pr, &dev).unwrap(),
    );
    let out = core_model.forward(&l, &r).unwrap();
    let rd = core_model.right_disparity(&l, &r).unwrap();
    let want: Vec<f32> = cbem_model
        .score(&l, &r, &out.disp, &out.sigma, Some(&rd))
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let (max, _) = abs_diff(&want, &score.data);
    assert!(max <= 1e-3, "engine score differs from candle by {max}");
    // the score does depend on the right view's disparity
    let (d, s) = engine.core(&pl, &pr, None).unwrap();
    let far = cbem_core::plane::Plane::filled(77, 50, 30.0);
    let moved = engine
        .cbem_score(&pl, &pr, &d, &s, Some(&far))
        .unwrap()
        .unwrap();
    assert!(abs_diff(&moved.data, &score.data).0 > 1e-3);
    // without it the graph cannot run: an error, not a score
    assert!(engine.cbem_score(&pl, &pr, &d, &s, None).is_err());
    // the post-filtered prediction runs through the same path
    let p = predict(
        &mut engine,
        &pl,
        &pr,
        None,
        &[Scale::ONE],
        WeightedMedian::DEFAULT,
        1,
        None,
    )
    .unwrap();
    assert!(p.score.data.iter().all(|&v| v > 0.0 && v < 1.0));
}
