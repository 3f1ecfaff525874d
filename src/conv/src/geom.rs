//! The geometry of one convolution and the pieces every kernel shares: the tile budget, the
//! thread count, a pointer tasks may share, and the parallel loop they run on.

use rayon::prelude::*;
use std::sync::OnceLock;

/// Full geometry of one convolution, in forward-convolution terms: `i` is the input (x)
/// spatial size, `o` the output (y) size, weights are `[cout, cin / groups, k..]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Geom {
    /// Batch size.
    pub n: usize,
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Channel groups (both channel counts are multiples of it).
    pub groups: usize,
    /// Input spatial size `[d, h, w]` (a depth of 1 for 2-D).
    pub i: [usize; 3],
    /// Output spatial size.
    pub o: [usize; 3],
    /// Kernel size.
    pub k: [usize; 3],
    /// Stride.
    pub s: [usize; 3],
    /// Zero padding on both sides.
    pub p: [usize; 3],
}

impl Geom {
    /// Input channels per group.
    pub fn cin_g(&self) -> usize {
        self.cin / self.groups
    }
    /// Output channels per group.
    pub fn cout_g(&self) -> usize {
        self.cout / self.groups
    }
    /// Taps of the kernel.
    pub fn kvol(&self) -> usize {
        self.k.iter().product()
    }
    /// Columns of the per-group weight matrix (= rows of the im2col buffer).
    pub fn kc(&self) -> usize {
        self.cin_g() * self.kvol()
    }
    /// Input pixels per channel.
    pub fn isz(&self) -> usize {
        self.i.iter().product()
    }
    /// Output pixels per channel.
    pub fn osz(&self) -> usize {
        self.o.iter().product()
    }
    /// Output rows, i.e. (depth, height) pairs; tiles are ranges of these.
    pub(crate) fn rows(&self) -> usize {
        self.o[0] * self.o[1]
    }
    /// Rows per tile so that a `krows x tile` buffer stays near the L2-sized budget.
    pub(crate) fn rows_per_tile(&self, krows: usize, elem: usize) -> usize {
        let cols = tile_bytes() / (krows * elem).max(1);
        (cols / self.o[2].max(1)).clamp(1, self.rows().max(1))
    }
}

/// Tile budget in bytes. Overridable with `CBEM_KERNELS_TILE_KB` because the best value
/// depends on the cache sizes of the machine; the default fits a per-core L2 of 1-2 MB.
pub(crate) fn tile_bytes() -> usize {
    static V: OnceLock<usize> = OnceLock::new();
    *V.get_or_init(|| {
        std::env::var("CBEM_KERNELS_TILE_KB")
            .ok()
            .and_then(|s| s.parse::<usize>().ok())
            .filter(|&v| v > 0)
            .map_or(768 << 10, |kb| kb << 10)
    })
}

pub(crate) fn num_threads() -> usize {
    rayon::current_num_threads().max(1)
}

/// Raw pointer that rayon tasks may share; every task writes a disjoint region.
#[derive(Clone, Copy)]
pub(crate) struct SyncPtr<T>(pub(crate) *mut T);
unsafe impl<T> Send for SyncPtr<T> {}
unsafe impl<T> Sync for SyncPtr<T> {}
impl<T> SyncPtr<T> {
    // A method (not field access) so closures capture the whole Sync wrapper.
    pub(crate) fn get(self) -> *mut T {
        self.0
    }
}

/// A parallel loop the kernels run their independent items on: rayon's pool for training, the
/// caller's (onnxruntime's intra-op pool in the runner) where another pool would compete for
/// the same cores.
pub trait Parallel: Sync {
    /// Threads the loop spreads over (sizes the work items).
    fn threads(&self) -> usize;
    /// Runs `f(i)` for every `i` in `0..n`, in any order and on any of its threads.
    fn for_each(&self, n: usize, f: &(dyn Fn(usize) + Sync));
}

/// The rayon pool the caller is in.
pub struct Rayon;

impl Parallel for Rayon {
    fn threads(&self) -> usize {
        num_threads()
    }
    fn for_each(&self, n: usize, f: &(dyn Fn(usize) + Sync)) {
        (0..n).into_par_iter().for_each(f);
    }
}
