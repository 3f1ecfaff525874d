//! Supervised pretraining on the SceneFlow layout (PNG frames, PFM disparity): the listing reads
//! a fixture written in that layout, smooth-L1 training lowers the error against the ground
//! truth, and `init_from` starts another run from the pretrained weights.

use cbem_core::dataset::{list_pairs, load_sample, Format};
use cbem_core::io::{write_pfm, write_raster_png};
use cbem_core::metrics::DispStats;
use cbem_core::synth::{domain, generate_pair};
use cbem_nn::config::ModelConfig;
use cbem_train::batch::{plane_tensor, tensor_plane};
use cbem_train::config::TrainConfig;
use cbem_train::core_training::{load_run, train, RunConfig, TrainOptions};
use std::path::Path;

/// Two synthetic pairs written as SceneFlow writes its frames.
fn sceneflow_fixture(root: &Path) {
    let mut cfg = domain("city-a").unwrap();
    cfg.size = 64;
    cfg.max_abs_disp = 12.0;
    for i in 0..2 {
        let p = generate_pair(&cfg, 21, i);
        let seq = root.join(format!("frames_cleanpass/TRAIN/A/000{i}"));
        let disp = root.join(format!("disparity/TRAIN/A/000{i}/left"));
        for d in [seq.join("left"), seq.join("right"), disp.clone()] {
            std::fs::create_dir_all(d).unwrap();
        }
        write_raster_png(&seq.join("left/0006.png"), &p.left).unwrap();
        write_raster_png(&seq.join("right/0006.png"), &p.right).unwrap();
        write_pfm(&disp.join("0006.pfm"), &p.disp).unwrap();
    }
}

fn epe(run: &Path, data: &Path) -> f64 {
    let (_, _, model) = load_run(run).unwrap();
    let mut st = DispStats::default();
    for p in list_pairs(data, Format::SceneFlow).unwrap() {
        let s = load_sample(&p).unwrap();
        let dev = candle_core::Device::Cpu;
        let out = model
            .forward(
                &plane_tensor(&s.left, &dev).unwrap(),
                &plane_tensor(&s.right, &dev).unwrap(),
            )
            .unwrap();
        let pred = tensor_plane(&out.disp).unwrap();
        st.accumulate(&pred.data, &s.disp.unwrap().data, -32.0, 32.0);
    }
    st.epe()
}

#[test]
fn supervised_sceneflow_pretraining_learns_and_initialises_another_run() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let data = t.join("sceneflow");
    sceneflow_fixture(&data);
    let mut tc = TrainConfig::preset("tiny3").unwrap();
    (tc.crop, tc.batch, tc.steps, tc.steps_per_epoch, tc.warmup) = (64, 2, 40, 40, 1);
    tc.supervised = true;
    tc.val_fraction = 0.0;
    let rc = RunConfig {
        model: ModelConfig::preset("tiny3").unwrap(),
        train: tc.clone(),
        data: data.clone(),
        format: "sceneflow".into(),
    };
    let opts = |out: &Path| TrainOptions {
        out: out.to_path_buf(),
        resume: false,
        progress: false,
        stop_at: None,
    };
    // the same run with no steps is the seeded initialisation
    let init = t.join("init");
    train(
        &RunConfig {
            train: TrainConfig {
                steps: 0,
                ..tc.clone()
            },
            ..rc.clone()
        },
        &opts(&init),
    )
    .unwrap();
    let pre = t.join("pre");
    train(&rc, &opts(&pre)).unwrap();
    let (before, after) = (epe(&init, &data), epe(&pre, &data));
    // 40 supervised steps on the training pairs themselves: the error must drop clearly
    assert!(after < 0.8 * before, "EPE {before:.3} -> {after:.3}");
    let log = std::fs::read_to_string(pre.join("log.jsonl")).unwrap();
    assert!(log.contains("\"supervised\""));

    // an unsupervised run initialised from it starts from its weights (lr 0: nothing moves)
    let mut tc2 = TrainConfig::preset("tiny3").unwrap();
    (tc2.crop, tc2.batch, tc2.steps, tc2.steps_per_epoch, tc2.lr) = (64, 1, 1, 1, 0.0);
    tc2.init_from = Some(pre.clone());
    let rc2 = RunConfig {
        train: tc2,
        ..rc.clone()
    };
    let fine = t.join("fine");
    train(&rc2, &opts(&fine)).unwrap();
    assert!((epe(&fine, &data) - after).abs() < 1e-9);
}
