//! Slice-level convolution kernels on NCDHW data (docs/DESIGN.md §7): register-blocked
//! implicit GEMM on AVX-512 / AVX2 with a portable im2col + gemm-crate fallback, forward and
//! backward, on the rayon pool. No tensor library: `cbem-kernels` wraps them as candle ops for
//! training, and the runner (which never links candle) as an onnxruntime operator.

#![warn(missing_docs)]

mod bf16;
mod engine;
mod geom;
mod implicit;
mod micro;
mod slab;
mod up;

pub use bf16::{bf16_kernel, conv_fwd_bf16_into, from_bf16, to_bf16};
pub use engine::{bias_grad, conv_bwd_data, conv_bwd_weight, conv_fwd, conv_fwd_f32_into, Elem};
pub use geom::{Geom, Parallel, Rayon};
pub use up::{conv_up_into, UpGeom};

/// Whether this process runs a register-blocked kernel (AVX-512 or AVX2 + FMA, unless
/// `CBEM_KERNELS_PORTABLE` is set); without one the kernels fall back to im2col + the gemm
/// crate on rayon's pool, which is no faster than onnxruntime's own convolution.
pub fn fast_kernel() -> bool {
    micro::enabled()
}

/// Whether this process runs the AVX-512 kernel (unless `CBEM_KERNELS_NO_AVX512` or
/// `CBEM_KERNELS_PORTABLE` is set): the kernel the runner prefers to onnxruntime's 3-D
/// convolution; the AVX2 one is only level with it there (docs/DESIGN.md §8).
pub fn wide_kernel() -> bool {
    micro::wide()
}
