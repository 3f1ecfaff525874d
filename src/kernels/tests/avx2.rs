//! The AVX2 + FMA kernel, forced with `CBEM_KERNELS_NO_AVX512` so that it is covered on
//! AVX-512 machines too (on a machine without AVX2 the process falls back to the portable path,
//! which these checks then cover). A separate binary because the kernel choice is made once
//! per process.

mod naive;

use candle_core::Result;

#[test]
fn avx2_path_matches_naive_loops() -> Result<()> {
    std::env::set_var("CBEM_KERNELS_NO_AVX512", "1");
    #[cfg(target_arch = "x86_64")]
    if !(std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")) {
        eprintln!("no AVX2 + FMA on this machine: checking the portable path instead");
    }
    naive::check_all_f32()
}
