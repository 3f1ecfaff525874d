//! Which register-blocked kernel this process runs, detected once.

use std::sync::atomic::{AtomicU8, Ordering};

/// An instruction set with a kernel in this module.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Isa {
    /// 32 registers of 16 f32 lanes.
    Avx512,
    /// 16 registers of 8 f32 lanes, with FMA.
    Avx2,
}

impl Isa {
    /// f32 lanes per vector register.
    pub(crate) fn lanes(self) -> usize {
        match self {
            Isa::Avx512 => 16,
            Isa::Avx2 => 8,
        }
    }

    /// Register-block shapes `(rows, vectors per row)` of the packed kernel. AVX-512 keeps 24
    /// accumulators of its 32 registers; AVX2 keeps 12 of 16, leaving room for the B vectors
    /// and the broadcast A value so that nothing spills inside the k loop.
    pub(crate) fn shapes(self) -> &'static [(usize, usize)] {
        match self {
            Isa::Avx512 => &[(8, 3), (6, 4), (12, 2)],
            Isa::Avx2 => &[(6, 2), (4, 3), (12, 1)],
        }
    }

    /// Time per issued multiply lane of a block shape, relative to the others. Measured on an
    /// AVX2-only AMD EPYC with 3x3x3 convolutions (docs/DESIGN.md §7): with 16 output channels
    /// on 256 px rows, (6, 2) blocks took 0.69-0.75x the time of (4, 3) ones although they
    /// waste 2 of their 18 rows, so a (4, 3) lane counts 1.3; unmeasured shapes count 1.
    pub(crate) fn lane_cost(self, shape: (usize, usize)) -> f64 {
        match (self, shape) {
            (Isa::Avx2, (4, 3)) => 1.3,
            _ => 1.0,
        }
    }
}

/// 0: not yet detected, 1: AVX-512, 2: AVX2, 3: none (portable path).
static MODE: AtomicU8 = AtomicU8::new(0);

/// The kernel this process runs, or `None` for the portable gemm-crate path.
/// `CBEM_KERNELS_PORTABLE` forces the portable path and `CBEM_KERNELS_NO_AVX512` caps the
/// choice at AVX2, so that every path can be tested and compared on one machine.
pub(crate) fn isa() -> Option<Isa> {
    match MODE.load(Ordering::Relaxed) {
        1 => Some(Isa::Avx512),
        2 => Some(Isa::Avx2),
        3 => None,
        _ => {
            let found = detect(
                std::env::var_os("CBEM_KERNELS_PORTABLE").is_some(),
                std::env::var_os("CBEM_KERNELS_NO_AVX512").is_some(),
            );
            let code = match found {
                Some(Isa::Avx512) => 1,
                Some(Isa::Avx2) => 2,
                None => 3,
            };
            MODE.store(code, Ordering::Relaxed);
            found
        }
    }
}

/// Whether a register-blocked kernel runs (else the engine uses im2col + the gemm crate).
pub(crate) fn enabled() -> bool {
    isa().is_some()
}

/// Whether the kernel this process runs is the AVX-512 one.
pub(crate) fn wide() -> bool {
    isa() == Some(Isa::Avx512)
}

#[cfg(target_arch = "x86_64")]
fn detect(portable: bool, no_avx512: bool) -> Option<Isa> {
    if portable {
        None
    } else if !no_avx512 && std::is_x86_feature_detected!("avx512f") {
        Some(Isa::Avx512)
    } else if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        Some(Isa::Avx2)
    } else {
        None
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn detect(_portable: bool, _no_avx512: bool) -> Option<Isa> {
    None
}
