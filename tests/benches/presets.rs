//! The per-preset table of issue 3: training step time and peak memory at a stated crop and batch,
//! and inference time and peak memory of candle and of onnxruntime at 512x512 and 1024x1024.
//!
//! `cargo bench -p cbem-tests --bench presets [-- --presets tiny,tiny3,small --sides 512,1024]`
//!
//! Every measurement runs in a child process of its own (this binary re-executed with
//! `--child ...`), so each peak-memory figure (the child's VmHWM) belongs to that measurement
//! alone. Models are seeded and untrained: speed and memory do not depend on the weights. Times
//! are medians of `--iters` runs after one warm-up; 2 threads throughout.

use candle_core::Device;
use cbem_core::metrics::median;
use cbem_runner::ort::Engine;
use cbem_tests::{textured_pair, write_untrained_run};
use cbem_train::batch::plane_tensor;
use cbem_train::bench::train_step;
use cbem_train::core_training::load_run;
use std::process::Command;
use std::time::Instant;

fn peak_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn arg(args: &[String], name: &str, default: &str) -> String {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
        .unwrap_or_else(|| default.to_string())
}

/// One measurement; prints "seconds peak_mib".
fn child(kind: &str, preset: &str, side: usize, iters: usize) -> anyhow::Result<()> {
    let secs = match kind {
        "train" => train_step(preset, side, 4, iters)?.step,
        "candle" | "ort" => {
            let tmp = tempfile::tempdir()?;
            let run = tmp.path().join("run");
            write_untrained_run(&run, preset, 1)?;
            let (l, r) = textured_pair(side, side, 7.0);
            let mut times = Vec::new();
            if kind == "candle" {
                let (_, _, model) = load_run(&run)?;
                let dev = Device::Cpu;
                let (lt, rt) = (plane_tensor(&l, &dev)?, plane_tensor(&r, &dev)?);
                for i in 0..=iters {
                    let t = Instant::now();
                    let out = model.forward(&lt, &rt)?;
                    let _ = out.disp.flatten_all()?.to_vec1::<f32>()?;
                    if i > 0 {
                        times.push(t.elapsed().as_secs_f64());
                    }
                }
            } else {
                let dir = tmp.path().join("model");
                cbem_train::export::export_run(&run, &dir, preset)?;
                let mut engine = Engine::load(cbem_tests::ort_env(), &dir, 2)?;
                for i in 0..=iters {
                    let t = Instant::now();
                    let _ = engine.run(&l, &r)?;
                    if i > 0 {
                        times.push(t.elapsed().as_secs_f64());
                    }
                }
            }
            median(times)
        }
        other => anyhow::bail!("unknown measurement {other}"),
    };
    println!("{secs} {}", peak_mib());
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--child") {
        let kind = &args[i + 1];
        let preset = &args[i + 2];
        let side: usize = args[i + 3].parse()?;
        let iters: usize = args[i + 4].parse()?;
        return child(kind, preset, side, iters);
    }
    let presets = arg(&args, "--presets", "tiny,tiny3,small");
    let sides = arg(&args, "--sides", "512,1024");
    let crop: usize = arg(&args, "--crop", "128").parse()?;
    let iters: usize = arg(&args, "--iters", "3").parse()?;
    let exe = std::env::current_exe()?;
    let measure = |kind: &str, preset: &str, side: usize| -> anyhow::Result<(f64, f64)> {
        let out = Command::new(&exe)
            .args([
                "--child",
                kind,
                preset,
                &side.to_string(),
                &iters.to_string(),
            ])
            .output()?;
        if !out.status.success() {
            // a child killed by the kernel's OOM killer has no stderr, only its signal
            use std::os::unix::process::ExitStatusExt;
            let why = match out.status.signal() {
                Some(9) => "killed (signal 9: out of memory?)".to_string(),
                Some(sig) => format!("killed by signal {sig}"),
                None => String::from_utf8_lossy(&out.stderr)
                    .lines()
                    .next()
                    .unwrap_or("failed")
                    .to_string(),
            };
            anyhow::bail!("{why}");
        }
        let text = String::from_utf8_lossy(&out.stdout);
        let mut it = text.split_whitespace().rev().take(2);
        let mib: f64 = it.next().unwrap_or("nan").parse()?;
        let secs: f64 = it.next().unwrap_or("nan").parse()?;
        Ok((secs, mib))
    };
    println!(
        "threads 2; train step at crop {crop} batch 4; inference on one pair; medians of {iters} after a warm-up; peak = the measuring process's VmHWM"
    );
    let mut header = "| preset | train step | train peak |".to_string();
    let mut rule = "|---|---|---|".to_string();
    let sides: Vec<usize> = sides
        .split(',')
        .map(|s| s.trim().parse())
        .collect::<Result<_, _>>()?;
    for s in &sides {
        header +=
            &format!(" candle {s} | candle {s} peak | ORT {s} | ORT {s} peak | candle/ORT {s} |");
        rule += "---|---|---|---|---|";
    }
    println!("{header}\n{rule}");
    // a failed measurement (e.g. out of memory) fills its cells instead of ending the table
    let cell = |r: &anyhow::Result<(f64, f64)>| match r {
        Ok((s, m)) => format!(" {s:.3} s | {m:.0} MiB |"),
        Err(e) => format!(" {e} | - |"),
    };
    for p in presets.split(',') {
        let mut row = format!("| {p} |{}", cell(&measure("train", p, crop)));
        for &s in &sides {
            let c = measure("candle", p, s);
            let o = measure("ort", p, s);
            let ratio = match (&c, &o) {
                (Ok((cs, _)), Ok((os, _))) => format!("{:.2}x", cs / os),
                _ => "-".into(),
            };
            row += &format!("{}{} {ratio} |", cell(&c), cell(&o));
        }
        println!("{row}");
    }
    Ok(())
}
