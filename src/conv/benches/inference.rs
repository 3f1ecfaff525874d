//! The runner's inference kernels on the default model's largest shapes (a 1024 px window,
//! docs/DESIGN.md §8), 2 threads unless RAYON_NUM_THREADS says otherwise: the stride-1 3-D
//! convolution in f32 and with bf16 operands (where the CPU has AVX-512 BF16), and the
//! phase-split upsampling transposed convolution. Each figure is the median of 5 runs made
//! alternately in this one process, so the machine's drift cancels in the ratios.
//!
//!   cargo bench -p cbem-conv --bench inference

use cbem_conv::{
    bf16_kernel, conv_fwd_bf16_into, conv_fwd_f32_into, conv_up_into, fast_kernel, Geom, Rayon,
    UpGeom,
};
use std::time::Instant;

const RUNS: usize = 5;

fn values(n: usize, seed: usize) -> Vec<f32> {
    (0..n)
        .map(|i| ((i * 7919 + seed) % 1000) as f32 / 1000.0 - 0.5)
        .collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn conv3d() {
    // (cin, cout, depth, side): the refinement stages' cost-volume convolutions
    let shapes = [
        (33, 16, 12, 256),
        (16, 16, 12, 256),
        (17, 8, 8, 512),
        (8, 8, 8, 512),
    ];
    for (cin, cout, d, side) in shapes {
        let i = [d, side, side];
        let g = Geom {
            n: 1,
            cin,
            cout,
            groups: 1,
            i,
            o: i,
            k: [3; 3],
            s: [1; 3],
            p: [1; 3],
        };
        let (x, w) = (values(cin * g.isz(), 1), values(cout * g.kc(), 2));
        let mut y = vec![0f32; cout * g.osz()];
        let gflop = 2.0 * (cout * g.kc() * g.osz()) as f64 / 1e9;
        let (mut tf, mut tb) = (Vec::new(), Vec::new());
        for _ in 0..RUNS {
            let t = Instant::now();
            conv_fwd_f32_into(&g, &x, &w, None, &mut y, &Rayon, None);
            tf.push(t.elapsed().as_secs_f64());
            if bf16_kernel() {
                let t = Instant::now();
                conv_fwd_bf16_into(&g, &x, &w, None, &mut y, &Rayon, None);
                tb.push(t.elapsed().as_secs_f64());
            }
        }
        let f = median(tf);
        let line = format!(
            "conv3d {cin:>2} -> {cout:>2}, {d} x {side} x {side}: f32 {:7.1} ms ({:4.0} GFLOP/s)",
            f * 1e3,
            gflop / f
        );
        if tb.is_empty() {
            println!("{line}; no AVX-512 BF16 on this CPU");
        } else {
            let b = median(tb);
            println!(
                "{line}, bf16 {:7.1} ms ({:4.0} GFLOP/s), ratio {:.2}",
                b * 1e3,
                gflop / b,
                b / f
            );
        }
    }
}

fn up() {
    // (cin, cout, input depth, input side): the hourglasses' ways up in stages 2 and 3
    for (cin, cout, d, side) in [(32, 16, 6, 128), (16, 8, 4, 256)] {
        let g = UpGeom {
            n: 1,
            cin,
            cout,
            i: [d, side, side],
        };
        let vox = d * side * side;
        let (x, w) = (values(cin * vox, 3), values(cin * cout * 27, 4));
        let mut y = vec![0f32; cout * 8 * vox];
        // the useful multiply-adds: each output voxel's 27 / 8 taps on average
        let gflop = 2.0 * (cin * cout * 27 * vox) as f64 / 1e9;
        let t: Vec<f64> = (0..RUNS)
            .map(|_| {
                let t = Instant::now();
                conv_up_into(&g, &x, &w, None, &mut y, &Rayon);
                t.elapsed().as_secs_f64()
            })
            .collect();
        let m = median(t);
        println!(
            "up {cin:>2} -> {cout:>2}, {d} x {side} x {side} -> x2: {:7.1} ms ({:4.0} GFLOP/s)",
            m * 1e3,
            gflop / m
        );
    }
}

fn main() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let _ = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build_global();
    }
    if !fast_kernel() {
        println!("no register-blocked kernel on this CPU: nothing to measure");
        return;
    }
    conv3d();
    up();
}
