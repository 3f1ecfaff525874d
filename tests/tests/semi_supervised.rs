//! The unsupervised loss with a supervised term on the labelled pairs of a mixed folder
//! (`TrainConfig::w_gt`, docs/DESIGN.md §6.1): batches bring ground truth only where a pair has
//! it, the term lowers the error on the labelled pairs, and a folder without labels is refused.

use cbem_core::dataset::{list_pairs, load_sample, Format};
use cbem_core::io::{write_pfm, write_raster_png};
use cbem_core::metrics::DispStats;
use cbem_core::synth::{domain, generate_pair};
use cbem_nn::config::ModelConfig;
use cbem_train::batch::{make_batch_gt, plane_tensor, tensor_plane, GroundTruth, TrainData};
use cbem_train::config::TrainConfig;
use cbem_train::core_training::{load_run, train, RunConfig, TrainOptions};
use std::path::Path;

/// `n` synthetic 64 px pairs in the folder layout, the first `labelled` with `disp/`.
fn folder_fixture(root: &Path, n: usize, labelled: usize) {
    let mut cfg = domain("city-a").unwrap();
    cfg.size = 64;
    cfg.max_abs_disp = 12.0;
    for d in ["left", "right", "disp"] {
        std::fs::create_dir_all(root.join(d)).unwrap();
    }
    for i in 0..n {
        let p = generate_pair(&cfg, 31, i);
        write_raster_png(&root.join(format!("left/p{i}.png")), &p.left).unwrap();
        write_raster_png(&root.join(format!("right/p{i}.png")), &p.right).unwrap();
        if i < labelled {
            write_pfm(&root.join(format!("disp/p{i}.pfm")), &p.disp).unwrap();
        }
    }
}

fn tiny_config(data: &Path, w_gt: f32) -> RunConfig {
    let mut tc = TrainConfig::preset("tiny3").unwrap();
    (tc.crop, tc.batch, tc.steps, tc.steps_per_epoch, tc.warmup) = (64, 2, 40, 40, 1);
    tc.val_fraction = 0.0;
    tc.w_gt = w_gt;
    RunConfig {
        model: ModelConfig::preset("tiny3").unwrap(),
        train: tc,
        data: data.to_path_buf(),
        format: "folder".into(),
    }
}

fn opts(out: &Path) -> TrainOptions {
    TrainOptions {
        out: out.to_path_buf(),
        resume: false,
        progress: false,
        stop_at: None,
    }
}

/// EPE of a run's final weights on the labelled pairs of `data`.
fn labelled_epe(run: &Path, data: &Path) -> f64 {
    let (_, _, model) = load_run(run).unwrap();
    let mut st = DispStats::default();
    let dev = candle_core::Device::Cpu;
    for p in list_pairs(data, Format::Folder).unwrap() {
        let s = load_sample(&p).unwrap();
        let Some(gt) = s.disp else { continue };
        let l = plane_tensor(&s.left, &dev).unwrap();
        let r = plane_tensor(&s.right, &dev).unwrap();
        let pred = tensor_plane(&model.forward(&l, &r).unwrap().disp).unwrap();
        st.accumulate(&pred.data, &gt.data, -32.0, 32.0);
    }
    st.epe()
}

#[test]
fn batches_bring_ground_truth_only_where_a_pair_has_it() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("mix");
    folder_fixture(&data, 4, 2);
    let all = TrainData::load(&data, Format::Folder, 0.0).unwrap();
    let mut tc = tiny_config(&data, 1.0).train;
    tc.batch = 8;
    let dev = candle_core::Device::Cpu;
    let want = GroundTruth::WhereKnown { dmax: 32.0 };
    let (l0, _, none) = make_batch_gt(&all, &tc, 3, &dev, GroundTruth::Skip).unwrap();
    let (l1, _, gt) = make_batch_gt(&all, &tc, 3, &dev, want).unwrap();
    assert!(none.is_none());
    // asking for the labels draws nothing from the step's random stream: the same crops
    let diff = (l0 - l1).unwrap().abs().unwrap().max_all().unwrap();
    assert_eq!(diff.to_scalar::<f32>().unwrap(), 0.0);
    // per crop the mask is all 0 (unlabelled pair) or mostly 1 (the generator marks occluded
    // pixels invalid, about 12 % of these crops); with 8 draws from 2 + 2 pairs this seed gives
    // both kinds
    let valid = gt.unwrap().1.flatten_from(1).unwrap();
    let kept: Vec<f32> = valid.mean(1).unwrap().to_vec1().unwrap();
    assert!(kept.iter().all(|&k| k == 0.0 || k > 0.5), "{kept:?}");
    assert!(
        kept.contains(&0.0) && kept.iter().any(|&k| k > 0.5),
        "{kept:?}"
    );
    // a required label on an unlabelled pair is an error, not a silent zero mask
    let required = GroundTruth::Required { dmax: 32.0 };
    assert!(make_batch_gt(&all, &tc, 3, &dev, required).is_err());
}

#[test]
fn the_supervised_term_lowers_the_error_of_the_labelled_pairs() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let data = t.join("mix");
    folder_fixture(&data, 4, 2);
    let init = t.join("init");
    let mut rc0 = tiny_config(&data, 0.0);
    rc0.train.steps = 0;
    train(&rc0, &opts(&init)).unwrap();
    let mixed = t.join("mixed");
    train(&tiny_config(&data, 5.0), &opts(&mixed)).unwrap();
    let (before, after) = (labelled_epe(&init, &data), labelled_epe(&mixed, &data));
    // measured: 6.50 -> 1.44 px with the term, 6.50 -> 5.51 without it (w_gt 0, the same
    // steps); halving the error separates the two with room for thread-order noise
    assert!(after < 0.5 * before, "EPE {before:.3} -> {after:.3}");
    let log = std::fs::read_to_string(mixed.join("log.jsonl")).unwrap();
    assert!(log.contains("\"labelled\""));
}

#[test]
fn a_supervised_term_needs_labelled_pairs_and_the_unsupervised_loss() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let data = t.join("unlabelled");
    folder_fixture(&data, 2, 0);
    let err = train(&tiny_config(&data, 1.0), &opts(&t.join("a"))).unwrap_err();
    assert!(
        err.to_string()
            .contains("no training pair has ground truth"),
        "{err}"
    );
    assert!(
        !t.join("a").exists(),
        "refused before the run folder is made"
    );
    let labelled = t.join("labelled");
    folder_fixture(&labelled, 2, 2);
    let mut rc = tiny_config(&labelled, 1.0);
    rc.train.supervised = true;
    assert!(train(&rc, &opts(&t.join("b"))).is_err());
}
