//! Register-blocked f32 GEMM for the shapes convolutions produce: few rows (output channels),
//! long rows of pixels. `C[m, n] (+)= A[m, k] * B[k, n]` with A packed in blocks of `mr` rows
//! and B read in place (row stride, or a table of row offsets for implicit GEMM), so neither
//! `dy` nor the padded input is copied into an im2col buffer. One kernel per instruction set
//! (AVX-512, AVX2 + FMA), chosen once per process; without either the engine falls back to the
//! gemm crate over im2col buffers.

#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
#[cfg(target_arch = "x86_64")]
mod avx512bf;
mod dispatch;
mod isa;
mod pack;

pub(crate) use dispatch::{gemm_at, gemm_bf16, gemm_packed, interleave_bf16};
pub(crate) use isa::{enabled, wide};
pub(crate) use pack::{avx512_shape, pack_a, BLayout, Mat, Packed, Store};
