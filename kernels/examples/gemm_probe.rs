//! Single-thread throughput of the gemm crate at the shapes the conv kernels feed it.
use std::time::Instant;

fn probe(m: usize, n: usize, k: usize, dst_rm: bool, rhs_t: bool) {
    let a = vec![0.5f32; m * k];
    let b = vec![0.25f32; k * n];
    let mut c = vec![0f32; m * n];
    let reps = (4e9 / (2.0 * (m * n * k) as f64)).max(1.0) as usize;
    let (dcs, drs) = if dst_rm {
        (1, n as isize)
    } else {
        (m as isize, 1)
    };
    let (rcs, rrs) = if rhs_t {
        (k as isize, 1)
    } else {
        (1, n as isize)
    };
    let t = Instant::now();
    for _ in 0..reps {
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                c.as_mut_ptr(),
                dcs,
                drs,
                false,
                a.as_ptr(),
                1,
                k as isize,
                b.as_ptr(),
                rcs,
                rrs,
                0.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
    }
    let s = t.elapsed().as_secs_f64();
    let micro = if dst_rm && !rhs_t {
        cbem_kernels::probe::micro_gflops(m, n, k)
    } else {
        None
    };
    println!(
        "m{m:5} n{n:5} k{k:5} dst_rm={dst_rm} rhs_t={rhs_t}: gemm {:.1} GFLOP/s, micro {micro:.1?}",
        2.0 * (m * n * k * reps) as f64 / s / 1e9
    );
}

fn main() {
    probe(1024, 1024, 1024, true, false);
    for n in [256, 512, 1024, 4096, 16384] {
        probe(32, n, 288, true, false);
    }
    probe(32, 512, 864, true, false);
    probe(32, 288, 1024, true, true);
    probe(32, 288, 4096, true, true);
    probe(144, 1024, 32, true, false);
    probe(144, 4096, 32, true, false);
}
