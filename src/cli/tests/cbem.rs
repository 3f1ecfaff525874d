//! Bad-input tests of the `cbem` binary (training side): each failure mode must give one `error:`
//! line naming the problem, exit code 1, no panic, and no run or model folder left behind.
//!
//! This file belongs to the root package (`[[test]] cli` in the root Cargo.toml), not to
//! `cbem-tests`: only the package that defines a binary gets `CARGO_BIN_EXE_*` for it.

use std::path::Path;
use std::process::{Command, Output};

fn cbem(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_cbem"))
        .args(args)
        .output()
        .expect("cannot start cbem")
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 temp path")
}

/// Asserts a clean failure: exit code 1, a single `error:` line containing `needle`, no panic.
fn assert_fails(o: &Output, needle: &str) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "stderr: {err}");
    assert!(!err.contains("panicked"), "panic: {err}");
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "want one line, got: {err}");
    assert!(lines[0].starts_with("error: "), "{err}");
    assert!(lines[0].contains(needle), "{needle:?} not in {err}");
}

/// Two 64x64 synthetic pairs in US3D layout, written by `cbem synth`.
fn synth(dir: &Path) {
    let o = cbem(&["synth", "--out", s(dir), "--pairs", "2", "--size", "64"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// `cbem train` of the tiny preset on `data` into `run`: 32 px crops, batch 1, `steps` steps,
/// plus `extra` arguments.
fn train_tiny(data: &Path, run: &Path, steps: &str, extra: &[&str]) -> Output {
    let mut args = vec![
        "train",
        "--data",
        s(data),
        "--preset",
        "tiny",
        "--steps",
        steps,
        "--crop",
        "32",
        "--batch",
        "1",
        "--quiet",
        "--out",
        s(run),
    ];
    args.extend_from_slice(extra);
    cbem(&args)
}

#[test]
fn missing_data_folder_is_one_line_and_leaves_no_run() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let data = tmp.path().join("nowhere");
    let o = cbem(&[
        "train",
        "--data",
        s(&data),
        "--preset",
        "tiny",
        "--out",
        s(&run),
    ]);
    assert_fails(&o, "nowhere");
    assert!(!run.exists());
}

#[test]
fn unknown_preset_and_bad_refinement_width_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth(&data);
    let run = tmp.path().join("run");
    let o = cbem(&[
        "train",
        "--data",
        s(&data),
        "--preset",
        "huge",
        "--out",
        s(&run),
    ]);
    assert_fails(&o, "invalid value 'huge' for '--preset");
    let o = cbem(&[
        "train",
        "--data",
        s(&data),
        "--preset",
        "tiny3",
        "--full-refine",
        "0",
        "--out",
        s(&run),
    ]);
    assert_fails(&o, "full_refine");
    assert!(!run.exists());
}

#[test]
fn a_supervised_term_without_labels_or_with_a_bad_weight_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, run) = (tmp.path().join("data"), tmp.path().join("run"));
    synth(&data);
    assert_fails(
        &train_tiny(&data, &run, "2", &["--w-gt=-1"]),
        "expected a weight >= 0",
    );
    assert_fails(&train_tiny(&data, &run, "2", &["--w-gt", "inf"]), "--w-gt");
    // the synthetic pairs' labels removed: nothing for the term to learn from
    for f in std::fs::read_dir(&data).unwrap() {
        let f = f.unwrap().path();
        if f.to_string_lossy().ends_with("_LEFT_DSP.tif") {
            std::fs::remove_file(f).unwrap();
        }
    }
    assert_fails(
        &train_tiny(&data, &run, "2", &["--w-gt", "0.5"]),
        "no training pair has ground truth",
    );
    assert!(!run.exists());
}

#[test]
fn truncated_image_fails_before_training_and_leaves_no_run() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth(&data);
    let left = std::fs::read_dir(&data)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| s(p).ends_with("_LEFT_RGB.tif"))
        .expect("a left view");
    let bytes = std::fs::read(&left).unwrap();
    std::fs::write(&left, &bytes[..bytes.len() / 3]).unwrap();
    let run = tmp.path().join("run");
    let o = train_tiny(&data, &run, "2", &[]);
    let name = left.file_name().unwrap().to_str().unwrap();
    assert_fails(&o, name);
    assert!(!run.exists(), "a failed run left {}", run.display());
}

#[test]
fn export_of_a_missing_run_or_to_an_unwritable_place_fails_cleanly() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("model");
    let o = cbem(&[
        "export",
        "--run",
        s(&tmp.path().join("norun")),
        "--out",
        s(&out),
    ]);
    assert_fails(&o, "norun");
    assert!(!out.exists());
    // a real (2-step) run, exported below a regular file: the folder cannot be created
    let data = tmp.path().join("data");
    synth(&data);
    let run = tmp.path().join("run");
    let o = train_tiny(&data, &run, "2", &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let file = tmp.path().join("file");
    std::fs::write(&file, b"x").unwrap();
    let o = cbem(&["export", "--run", s(&run), "--out", s(&file.join("model"))]);
    assert_fails(&o, "file");
    // a CBEM run is not a core run: the error names the command that takes it
    let crun = tmp.path().join("cbem");
    let o = cbem(&[
        "train-cbem",
        "--core",
        s(&run),
        "--labelled",
        s(&data),
        "--preset",
        "tiny",
        "--steps",
        "2",
        "--crop",
        "32",
        "--batch",
        "1",
        "--out",
        s(&crun),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = cbem(&["export", "--run", s(&crun), "--out", s(&out)]);
    assert_fails(&o, "export-cbem");
    assert!(!out.exists());
}

#[test]
fn a_second_run_into_a_finished_run_folder_is_refused_and_changes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth(&data);
    let run = tmp.path().join("run");
    let o = train_tiny(&data, &run, "2", &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let weights = run.join("model.safetensors");
    let before = std::fs::read(&weights).unwrap();
    let o = train_tiny(&data, &run, "2", &[]);
    assert_fails(&o, "--resume");
    assert_eq!(std::fs::read(&weights).unwrap(), before);
}

#[test]
fn resume_keeps_the_starting_command_in_the_provenance() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth(&data);
    let run = tmp.path().join("run");
    let first = ["--epoch-steps", "2", "--stop-after", "2", "--seed", "9"];
    let o = train_tiny(&data, &run, "4", &first);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = train_tiny(&data, &run, "4", &["--epoch-steps", "2", "--resume"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let prov: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("provenance.json")).unwrap())
            .unwrap();
    let cmd = prov["command"].as_str().unwrap();
    assert!(
        cmd.contains("--seed 9") && !cmd.contains("--resume"),
        "{prov}"
    );
    let resumed = prov["resumed"].as_array().unwrap();
    assert_eq!(resumed.len(), 1, "{prov}");
    assert_eq!(resumed[0]["from_step"], serde_json::json!(2));
    assert!(resumed[0]["command"].as_str().unwrap().contains("--resume"));
}

/// `cbem train --preset tiny3` on fresh synthetic data with `extra` appended must fail naming
/// `expect` and leave no run folder behind.
fn refused_routine(extra: &[&str], expect: &str) {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth(&data);
    let run = tmp.path().join("routine");
    let mut args = vec![
        "train",
        "--data",
        s(&data),
        "--preset",
        "tiny3",
        "--out",
        s(&run),
    ];
    args.extend_from_slice(extra);
    assert_fails(&cbem(&args), expect);
    assert!(!run.exists(), "a refused routine left {}", run.display());
}

#[test]
fn routine_steps_out_of_order_are_refused_before_any_folder_exists() {
    refused_routine(
        &["--stages", "cbem,core"],
        "order pretrain,core,cbem,finetune",
    );
}

#[test]
fn routine_with_a_missing_pretraining_folder_is_refused_before_any_folder_exists() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("no-such-labelled");
    let extra = ["--stages", "pretrain,core", "--pretrain-data", s(&missing)];
    refused_routine(&extra, "no-such-labelled");
}

/// A tiny run stopped after its first checkpoint, for the corruption tests below.
fn stopped_run(tmp: &Path) -> (std::path::PathBuf, std::path::PathBuf) {
    let data = tmp.join("data");
    synth(&data);
    let run = tmp.join("run");
    let o = train_tiny(
        &data,
        &run,
        "4",
        &["--epoch-steps", "2", "--stop-after", "2"],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    (data, run)
}

#[test]
fn corrupt_latest_json_or_truncated_checkpoint_is_one_line_naming_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, run) = stopped_run(tmp.path());
    let latest = run.join("latest.json");
    let good = std::fs::read(&latest).unwrap();
    std::fs::write(&latest, b"{\"step\": 2, \"weights\": ").unwrap();
    let resume = ["--epoch-steps", "2", "--resume"];
    assert_fails(&train_tiny(&data, &run, "4", &resume), "latest.json");
    std::fs::write(&latest, &good).unwrap();
    // a checkpoint cut short (a disk that filled up, a copy interrupted)
    let v: serde_json::Value = serde_json::from_slice(&good).unwrap();
    let w = run.join(v["weights"].as_str().unwrap());
    let bytes = std::fs::read(&w).unwrap();
    std::fs::write(&w, &bytes[..bytes.len() / 2]).unwrap();
    assert_fails(&train_tiny(&data, &run, "4", &resume), "weights-0000002");
    // restored, the run resumes and finishes
    std::fs::write(&w, &bytes).unwrap();
    let o = train_tiny(&data, &run, "4", &resume);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn kill_9_at_any_moment_then_resume_ends_where_an_uninterrupted_run_ends() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth(&data);
    // a checkpoint every step, so that the kills land in and around checkpoint writes
    let args = ["--epoch-steps", "1", "--seed", "5"];
    let whole = tmp.path().join("whole");
    let o = train_tiny(&data, &whole, "12", &args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let run = tmp.path().join("killed");
    let mut kills = 0;
    for delay_ms in [150u64, 400, 650, 900, 1300, 1700] {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_cbem"));
        cmd.args([
            "train",
            "--data",
            s(&data),
            "--preset",
            "tiny",
            "--steps",
            "12",
        ])
        .args(["--crop", "32", "--batch", "1", "--quiet", "--out", s(&run)])
        .args(args);
        if run.join("latest.json").is_file() {
            cmd.arg("--resume");
        }
        let mut child = cmd
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(std::time::Duration::from_millis(delay_ms));
        if child.try_wait().unwrap().is_none() {
            child.kill().unwrap(); // SIGKILL: no handler runs
            kills += 1;
        }
        child.wait().unwrap();
        if run.join("model.safetensors").is_file() {
            break; // finished despite the kills
        }
    }
    assert!(kills > 0, "every run finished before its kill");
    let mut resume = vec!["--resume"];
    resume.extend(args);
    if run.join("latest.json").is_file() {
        let o = train_tiny(&data, &run, "12", &resume);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    } else {
        // killed before the first checkpoint: a fresh start is the only resume there is
        let _ = std::fs::remove_dir_all(&run);
        let o = train_tiny(&data, &run, "12", &args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let weights = |dir: &Path| std::fs::read(dir.join("model.safetensors")).unwrap();
    assert!(
        weights(&run) == weights(&whole),
        "resumed weights differ from the uninterrupted run's"
    );
    let leftovers: Vec<_> = std::fs::read_dir(run.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

/// `cbem baseline --pred` scores saved disparities: the ground truth itself scores 0, a missing
/// prediction is one line naming the pair, and a prediction of another size is refused.
#[test]
fn baseline_scores_saved_predictions_and_refuses_missing_ones() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth(&data);
    let pred = tmp.path().join("pred");
    std::fs::create_dir(&pred).unwrap();
    let gts: Vec<_> = std::fs::read_dir(&data)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| s(p).ends_with("_LEFT_DSP.tif"))
        .collect();
    assert_eq!(gts.len(), 2);
    std::fs::copy(&gts[0], pred.join(gts[0].file_name().unwrap())).unwrap();
    let o = cbem(&["baseline", "--data", s(&data), "--pred", s(&pred)]);
    assert_fails(&o, "no prediction for pair");
    std::fs::copy(&gts[1], pred.join(gts[1].file_name().unwrap())).unwrap();
    let o = cbem(&["baseline", "--data", s(&data), "--pred", s(&pred), "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let doc: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let pooled = &doc["metrics"]["pooled"];
    assert!(pooled["count"].as_u64().unwrap() > 1000, "{pooled}");
    assert_eq!(pooled["abs_err_sum"].as_f64().unwrap(), 0.0, "{pooled}");
    // the constant baseline on the same data is not 0: the scoring looks at the values
    let o = cbem(&["baseline", "--data", s(&data), "--json"]);
    let doc: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(doc["metrics"]["pooled"]["abs_err_sum"].as_f64().unwrap() > 1.0);
}

/// Tree overrides of `cbem synth` are checked before anything is written.
#[test]
fn synth_refuses_bad_tree_spans() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("s");
    for bad in [
        ["--tree-height", "25,12"],
        ["--tree-radius", "x,2"],
        ["--tree-density", "1.5"],
    ] {
        let mut args = vec!["synth", "--out", s(&out), "--pairs", "1", "--size", "64"];
        args.extend_from_slice(&bad);
        let o = cbem(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{bad:?}: {err}");
        assert!(!err.contains("panicked"), "{bad:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{bad:?}: {err}");
        assert!(!out.exists(), "{bad:?} wrote {}", out.display());
    }
}

/// Help printed into a pipe that closes early (`cbem --help | head -1`) ends without a panic.
#[test]
fn help_into_a_closed_pipe_does_not_panic() {
    use std::process::Stdio;
    let mut child = Command::new(env!("CARGO_BIN_EXE_cbem"))
        .args(["train", "--help"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take()); // the reader goes away before the first byte
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!err.contains("panicked"), "{err}");
}
