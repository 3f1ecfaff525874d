//! Side-by-side timings: cbem-kernels vs candle 0.11.1's built-in path (conv3d = depth taps
//! stacked into one conv2d, as in docs/DESIGN.md §7). Run with
//! `cargo bench --bench conv [-- FILTER]`; `BENCH_RUNS` sets the number of timed runs.
//! Our cases run first so that the VmHWM printed after our conv3d fwd+bwd is not inflated by
//! candle's much larger im2col buffers.

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use cbem_kernels::{
    conv2d, conv2d_relu, conv3d, conv_transpose2d, conv_transpose3d, mse_loss, Conv2dParams,
    Conv3dParams, ConvTranspose2dParams, ConvTranspose3dParams,
};
use std::time::Instant;

#[repr(C)]
struct Timespec {
    sec: i64,
    nsec: i64,
}

extern "C" {
    fn clock_gettime(clk: i32, ts: *mut Timespec) -> i32;
}

/// CPU time of the whole process (all threads), in ms: on a shared machine this shows the
/// work done independently of how much of the wall time other processes took.
fn cpu_ms() -> f64 {
    const CLOCK_PROCESS_CPUTIME_ID: i32 = 2;
    let mut ts = Timespec { sec: 0, nsec: 0 };
    // SAFETY: plain libc call writing into a properly laid out timespec.
    unsafe { clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    ts.sec as f64 * 1e3 + ts.nsec as f64 * 1e-6
}

/// Median wall ms and median process-CPU ms of `runs` timed runs after one warm-up.
fn median_ms(runs: usize, mut f: impl FnMut() -> Result<()>) -> Result<(f64, f64)> {
    f()?;
    let mut wall = Vec::new();
    let mut cpu = Vec::new();
    for _ in 0..runs {
        let (a, c) = (Instant::now(), cpu_ms());
        f()?;
        cpu.push(cpu_ms() - c);
        wall.push(a.elapsed().as_secs_f64() * 1e3);
    }
    wall.sort_by(|a, b| a.total_cmp(b));
    cpu.sort_by(|a, b| a.total_cmp(b));
    Ok((wall[wall.len() / 2], cpu[cpu.len() / 2]))
}

fn vm_hwm_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// candle's stand-in for conv3d (stride 1): depth taps stacked into channels, one conv2d.
fn candle_conv3d(x: &Tensor, w: &Tensor, pad: usize) -> Result<Tensor> {
    let (n, c, d, h, wd) = x.dims5()?;
    let (co, _, kd, kh, kw) = w.dims5()?;
    let xp = x.pad_with_zeros(2, pad, pad)?;
    let taps = (0..kd)
        .map(|z| xp.narrow(2, z, d))
        .collect::<Result<Vec<_>>>()?;
    let st = Tensor::cat(&taps, 1)?
        .permute((0, 2, 1, 3, 4))?
        .reshape((n * d, kd * c, h, wd))?;
    let w2 = w.permute((0, 2, 1, 3, 4))?.reshape((co, kd * c, kh, kw))?;
    let y = st.conv2d(&w2, pad, 1, 1, 1)?;
    y.reshape((n, d, co, h, wd))?
        .permute((0, 2, 1, 3, 4))?
        .contiguous()
}

#[derive(Clone, Copy, PartialEq)]
enum Impl {
    /// Our convolutions, candle's ReLU and MSE.
    Ours,
    /// Our convolutions with the ReLU fused in, and our MSE loss.
    OursFused,
    Candle,
}

/// The reference net: 4 conv3x3 x 32 ch, ReLU between, MSE, AdamW lr 1e-3.
struct TrainStep {
    ws: Vec<Var>,
    bs: Vec<Var>,
    opt: AdamW,
    x: Tensor,
    t: Tensor,
    which: Impl,
}

impl TrainStep {
    fn new(which: Impl) -> Result<Self> {
        let dev = Device::Cpu;
        let mut ws = Vec::new();
        let mut bs = Vec::new();
        for i in 0..4 {
            let cin = if i == 0 { 3 } else { 32 };
            let scale = (1.0 / (cin * 9) as f64).sqrt();
            ws.push(Var::from_tensor(
                &(Tensor::randn(0f32, 1., (32, cin, 3, 3), &dev)? * scale)?,
            )?);
            bs.push(Var::zeros(32, DType::F32, &dev)?);
        }
        let params = ParamsAdamW {
            lr: 1e-3,
            ..Default::default()
        };
        let opt = AdamW::new(ws.iter().chain(&bs).cloned().collect(), params)?;
        let x = Tensor::randn(0f32, 1., (2, 3, 256, 256), &dev)?;
        let t = Tensor::randn(0f32, 1., (2, 32, 256, 256), &dev)?;
        Ok(Self {
            ws,
            bs,
            opt,
            x,
            t,
            which,
        })
    }

    fn step(&mut self) -> Result<f32> {
        let mut y = self.x.clone();
        for i in 0..4 {
            let (w, b) = (self.ws[i].as_tensor(), self.bs[i].as_tensor());
            let p = Conv2dParams::new(1, 1);
            y = match self.which {
                Impl::OursFused if i < 3 => conv2d_relu(&y, w, Some(b), p)?,
                Impl::Ours | Impl::OursFused => conv2d(&y, w, Some(b), p)?,
                Impl::Candle => y
                    .conv2d(w, 1, 1, 1, 1)?
                    .broadcast_add(&b.reshape((1, 32, 1, 1))?)?,
            };
            if i < 3 && self.which != Impl::OursFused {
                y = y.relu()?;
            }
        }
        let loss = if self.which == Impl::OursFused {
            mse_loss(&y, &self.t)?
        } else {
            (y - &self.t)?.sqr()?.mean_all()?
        };
        self.opt.backward_step(&loss)?;
        loss.to_scalar::<f32>()
    }
}

struct Row {
    name: &'static str,
    gflop: f64,
    /// (wall ms, process CPU ms)
    ours: (f64, f64),
    candle: (f64, f64),
}

fn main() -> Result<()> {
    let filter: Option<String> = std::env::args().skip(1).find(|a| !a.starts_with("--"));
    let runs: usize = std::env::var("BENCH_RUNS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let on = |n: &str| filter.as_ref().is_none_or(|f| n.contains(f.as_str()));
    let dev = Device::Cpu;
    println!(
        "threads: candle/rayon {} | runs {runs} (median) | tile {} KB",
        candle_core::utils::get_num_threads(),
        std::env::var("CBEM_KERNELS_TILE_KB").unwrap_or_else(|_| "default".into())
    );

    let x2 = Tensor::randn(0f32, 1., (2, 32, 256, 256), &dev)?;
    let w2 = (Tensor::randn(0f32, 1., (32, 32, 3, 3), &dev)? * 0.1)?;
    let f2 = 2.0 * 2.0 * 65536.0 * 32.0 * 32.0 * 9.0 / 1e9;
    let x3 = Tensor::randn(0f32, 1., (1, 32, 24, 128, 128), &dev)?;
    let w3 = (Tensor::randn(0f32, 1., (32, 32, 3, 3, 3), &dev)? * 0.1)?;
    let f3 = 2.0 * 24.0 * 16384.0 * 32.0 * 32.0 * 27.0 / 1e9;
    // Input of the 2x upsampling back to 1x32x24x128x128.
    let xs = Tensor::randn(0f32, 1., (1, 32, 12, 64, 64), &dev)?;
    let p2 = Conv2dParams::new(1, 1);
    let p3 = Conv3dParams::new(1, 1);

    let fwd_bwd = |which: Impl, x: &Tensor, w: &Tensor, three: bool| -> Result<()> {
        let (xv, wv) = (Var::from_tensor(x)?, Var::from_tensor(w)?);
        let y = match (which, three) {
            (Impl::Ours | Impl::OursFused, false) => {
                conv2d(xv.as_tensor(), wv.as_tensor(), None, p2)?
            }
            (Impl::Ours | Impl::OursFused, true) => {
                conv3d(xv.as_tensor(), wv.as_tensor(), None, p3)?
            }
            (Impl::Candle, false) => xv.as_tensor().conv2d(wv.as_tensor(), 1, 1, 1, 1)?,
            (Impl::Candle, true) => candle_conv3d(xv.as_tensor(), wv.as_tensor(), 1)?,
        };
        let g = y.sqr()?.mean_all()?.backward()?;
        let _ = (g.get(&xv).expect("dx"), g.get(&wv).expect("dw"));
        Ok(())
    };
    let run_case = |name: &str, which: Impl| -> Result<(f64, f64)> {
        let slow = which == Impl::Candle && name.starts_with("conv3d");
        let n = if slow { runs.min(3) } else { runs };
        match name {
            "conv2d-fwd" => median_ms(n, || {
                match which {
                    Impl::Ours | Impl::OursFused => conv2d(&x2, &w2, None, p2)?,
                    Impl::Candle => x2.conv2d(&w2, 1, 1, 1, 1)?,
                };
                Ok(())
            }),
            "conv2d-fwd+bwd" => median_ms(n, || fwd_bwd(which, &x2, &w2, false)),
            "conv_transpose2d" => median_ms(n, || {
                match which {
                    Impl::Ours | Impl::OursFused => {
                        conv_transpose2d(&x2, &w2, None, ConvTranspose2dParams::new(1, 1, 0))?
                    }
                    Impl::Candle => x2.conv_transpose2d(&w2, 1, 0, 1, 1)?,
                };
                Ok(())
            }),
            "conv3d-fwd" => median_ms(n, || {
                match which {
                    Impl::Ours | Impl::OursFused => conv3d(&x3, &w3, None, p3)?,
                    Impl::Candle => candle_conv3d(&x3, &w3, 1)?,
                };
                Ok(())
            }),
            "conv3d-fwd+bwd" => median_ms(n, || fwd_bwd(which, &x3, &w3, true)),
            // Hourglass down/up-sampling; candle has no direct equivalent, so ours only.
            "conv3d-s2-fwd" | "conv_transpose3d-up2x" if which == Impl::Candle => {
                Ok((f64::NAN, f64::NAN))
            }
            "conv3d-s2-fwd" => median_ms(n, || {
                conv3d(&x3, &w3, None, Conv3dParams::new(2, 1)).map(|_| ())
            }),
            "conv_transpose3d-up2x" => median_ms(n, || {
                conv_transpose3d(&xs, &w3, None, ConvTranspose3dParams::upsample2x()).map(|_| ())
            }),
            "train-step" | "train-step-fused" => {
                let fused = name.ends_with("fused") && which == Impl::Ours;
                let mut ts = TrainStep::new(if fused { Impl::OursFused } else { which })?;
                median_ms(n, || ts.step().map(|_| ()))
            }
            _ => unreachable!(),
        }
    };
    // Forward + data grad + weight grad; the first train layer needs no data grad.
    let train_flops = {
        let first = 2.0 * 2.0 * 65536.0 * 32.0 * 27.0 / 1e9;
        (first + 3.0 * f2) + (first + 3.0 * f2) + 3.0 * f2
    };
    let mut rows: Vec<Row> = [
        ("conv2d-fwd", f2),
        ("conv2d-fwd+bwd", 3.0 * f2),
        ("conv_transpose2d", f2),
        ("conv3d-fwd", f3),
        ("conv3d-fwd+bwd", 3.0 * f3),
        ("conv3d-s2-fwd", f3 / 8.0),
        ("conv_transpose3d-up2x", f3 / 8.0),
        ("train-step", train_flops),
        ("train-step-fused", train_flops),
    ]
    .into_iter()
    .filter(|(n, _)| on(n))
    .map(|(name, gflop)| Row {
        name,
        gflop,
        ours: (f64::NAN, f64::NAN),
        candle: (f64::NAN, f64::NAN),
    })
    .collect();

    for r in rows.iter_mut() {
        r.ours = run_case(r.name, Impl::Ours)?;
        if r.name == "conv3d-fwd+bwd" {
            println!(
                "peak RSS (VmHWM) after our conv3d fwd+bwd: {:.0} MB",
                vm_hwm_mb()
            );
        }
    }
    // Cross-check before timing candle: the stacked-conv2d stand-in must agree with ours.
    if on("conv3d") {
        let a = conv3d(&x3, &w3, None, p3)?;
        let b = candle_conv3d(&x3, &w3, 1)?;
        let d = (a - b)?.abs()?.max_all()?.to_scalar::<f32>()?;
        println!("conv3d ours vs stacked conv2d: max abs diff {d:.2e}");
    }
    if std::env::var("BENCH_SKIP_CANDLE").is_err() {
        let mut plain_step = (f64::NAN, f64::NAN);
        for r in rows.iter_mut() {
            // The fused row differs only on our side; candle's step is the same net.
            if r.name == "train-step-fused" && !plain_step.0.is_nan() {
                r.candle = plain_step;
                continue;
            }
            r.candle = run_case(r.name, Impl::Candle)?;
            if r.name.starts_with("train-step") {
                plain_step = r.candle;
            }
        }
    }
    println!("\n| case | GFLOP | ours ms | ours GFLOP/s | ours CPU ms | candle ms | candle GFLOP/s | candle CPU ms | speed-up |");
    println!("|---|---|---|---|---|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} | {:.2} | {:.1} | {:.0} | {:.0} | {:.1} | {:.0} | {:.0} | {:.1}x |",
            r.name,
            r.gflop,
            r.ours.0,
            r.gflop / r.ours.0 * 1e3,
            r.ours.1,
            r.candle.0,
            r.gflop / r.candle.0 * 1e3,
            r.candle.1,
            r.candle.0 / r.ours.0
        );
    }
    println!("final VmHWM: {:.0} MB", vm_hwm_mb());
    Ok(())
}
