//! The runner's own 3-D convolution and upsampling transposed convolution as onnxruntime
//! custom operators (docs/DESIGN.md §8).
//!
//! onnxruntime's CPU Conv runs a 3-D convolution as an im2col buffer and one SGEMM, at 40-65
//! GFLOP/s on the core's cost volumes. The project's kernels (`cbem-conv`, the ones training
//! uses) multiply in place (implicit GEMM, register-blocked AVX-512 / AVX2), 1.3-1.9x faster on
//! those nodes. The runner retargets eligible Conv nodes to this operator when it loads a graph
//! ([`super::rewrite`]); the model files themselves stay standard ONNX.

use cbem_conv::{
    bf16_kernel, conv_fwd_bf16_into, conv_fwd_f32_into, conv_up_into, Geom, Parallel, UpGeom,
};
use ort::operator::{
    BoxedKernel, ComputeContext, KernelContext, Operator, OperatorInput, OperatorOutput,
};
use ort::value::TensorElementType;

/// The operator domain the retargeted nodes name.
pub const DOMAIN: &str = "ai.cbem";
/// The domain's version.
pub const DOMAIN_VERSION: u64 = 1;
/// The operator's name: Conv's inputs (X, W, optional B) and attributes (kernel_shape, pads,
/// strides, group), 3-D only, plus an optional fused leaky ReLU ([`LEAKY_ATTR`]).
pub const CONV3D_OP: &str = "Conv3d";
/// The upsampling operator's name: ConvTranspose's inputs (X, W `[cin, cout, 3, 3, 3]`,
/// optional B) and attributes, for the one case it computes: stride 2, padding 1, output
/// padding 1 on every axis (the hourglasses' way up), each axis of X doubled.
pub const UP3D_OP: &str = "ConvUp3d";
/// The attribute carrying the slope of a fused leaky ReLU (0: ReLU) on a retargeted node.
pub const LEAKY_ATTR: &str = "leaky_alpha";

/// The operator; its kernels run on the session's intra-op pool of `threads` threads, with
/// bf16 operands (f32 sums) for stride-1 nodes when `bf16` is set and the CPU has the kernel.
pub struct Conv3dOp {
    threads: usize,
    bf16: bool,
}

impl Conv3dOp {
    /// The operator for sessions with `threads` intra-op threads; `bf16` asks for bf16 operands.
    pub fn new(threads: usize, bf16: bool) -> Self {
        Conv3dOp {
            threads: threads.max(1),
            bf16: bf16 && bf16_kernel(),
        }
    }
}

/// Conv's and ConvTranspose's inputs, as both operators take them: X, W and an optional B.
fn conv_inputs() -> [OperatorInput; 3] {
    [
        OperatorInput::required(TensorElementType::Float32),
        OperatorInput::required(TensorElementType::Float32),
        OperatorInput::optional(TensorElementType::Float32),
    ]
}

fn err(msg: String) -> ort::Error {
    ort::Error::new(msg)
}

/// `v` as three non-negative sizes (a missing attribute: `default`).
fn three(v: Option<Vec<i64>>, default: usize, what: &str) -> ort::Result<[usize; 3]> {
    let Some(v) = v else {
        return Ok([default; 3]);
    };
    let u: Vec<usize> = v.iter().filter_map(|&x| usize::try_from(x).ok()).collect();
    match u[..] {
        [a, b, c] => Ok([a, b, c]),
        // the rewrite only retargets symmetric padding; the first half is the begin pads
        [a, b, c, ..] if u.len() == 6 && u[..3] == u[3..] => Ok([a, b, c]),
        _ => Err(err(format!("{CONV3D_OP}: bad {what} {v:?}"))),
    }
}

/// A node's kernel shape, pads (the begin half) and strides.
fn window_attrs(kctx: &KernelContext<'_>) -> ort::Result<[[usize; 3]; 3]> {
    Ok([
        three(kctx.get::<Vec<i64>>("kernel_shape"), 0, "kernel_shape")?,
        three(kctx.get::<Vec<i64>>("pads"), 0, "pads")?,
        three(kctx.get::<Vec<i64>>("strides"), 1, "strides")?,
    ])
}

impl Operator for Conv3dOp {
    type Kernel<'attr> = BoxedKernel<'attr>;

    fn name(&self) -> &str {
        CONV3D_OP
    }

    fn inputs(&self) -> impl IntoIterator<Item = OperatorInput> {
        conv_inputs()
    }

    fn outputs(&self) -> impl IntoIterator<Item = OperatorOutput> {
        [OperatorOutput::required(TensorElementType::Float32)]
    }

    fn create_kernel<'attr>(
        &self,
        kctx: &KernelContext<'attr>,
    ) -> ort::Result<Self::Kernel<'attr>> {
        let [k, p, s] = window_attrs(kctx)?;
        let groups = kctx.get::<i64>("group").unwrap_or(1);
        let groups = usize::try_from(groups)
            .ok()
            .filter(|&g| g > 0)
            .ok_or_else(|| err(format!("{CONV3D_OP}: bad group {groups}")))?;
        let leaky = kctx.get::<f32>(LEAKY_ATTR);
        let (threads, bf16) = (self.threads, self.bf16 && s == [1; 3]);
        Ok(Box::new(move |ctx: &ComputeContext| {
            compute(ctx, (threads, bf16), (k, p, s, groups), leaky)
        }))
    }
}

/// The kernel's loops on onnxruntime's own intra-op pool, so that no second pool competes with
/// it for the cores (a rayon pool beside it ran the 2048 px scene at --scales 1 in 9.1 s/Mpx
/// against 6.3 for onnxruntime's Conv).
struct OrtPool<'a> {
    ctx: &'a ComputeContext,
    threads: usize,
    failed: std::sync::atomic::AtomicBool,
}

// SAFETY: the compute context is only used to call onnxruntime's thread-safe ParallelFor.
unsafe impl Sync for OrtPool<'_> {}

impl Parallel for OrtPool<'_> {
    fn threads(&self) -> usize {
        self.threads
    }
    fn for_each(&self, n: usize, f: &(dyn Fn(usize) + Sync)) {
        if n == 0 {
            return;
        }
        let f = SendFn(f);
        let r = self
            .ctx
            .par_for(n, n.min(self.threads * 8), move |i| (f.0)(i));
        if r.is_err() {
            self.failed
                .store(true, std::sync::atomic::Ordering::Relaxed);
        }
    }
}

/// A shared reference to a Sync closure, sendable to onnxruntime's workers.
#[derive(Clone, Copy)]
struct SendFn<'a>(&'a (dyn Fn(usize) + Sync));
// SAFETY: the closure is Sync, so sharing the reference across threads is sound.
unsafe impl Send for SendFn<'_> {}

/// One run of the kernel: checks the shapes against the attributes, then convolves.
fn compute(
    ctx: &ComputeContext,
    (threads, bf16): (usize, bool),
    (k, p, s, groups): ([usize; 3], [usize; 3], [usize; 3], usize),
    leaky: Option<f32>,
) -> ort::Result<()> {
    let missing = || err(format!("{CONV3D_OP}: missing input"));
    let x = ctx.input(0)?.ok_or_else(missing)?;
    let w = ctx.input(1)?.ok_or_else(missing)?;
    let b = ctx.input(2)?;
    let (xs, xd) = x.try_extract_tensor::<f32>()?;
    let (ws, wd) = w.try_extract_tensor::<f32>()?;
    let bd = match &b {
        Some(b) => Some(b.try_extract_tensor::<f32>()?.1),
        None => None,
    };
    let dims = |sh: &[i64]| -> Vec<usize> {
        sh.iter()
            .map(|&d| usize::try_from(d).unwrap_or(0))
            .collect()
    };
    let (xs, ws) = (dims(xs), dims(ws));
    let (n, cin) = (xs.first().copied(), xs.get(1).copied());
    let cout = ws.first().copied().unwrap_or(0);
    let ok = xs.len() == 5
        && ws.len() == 5
        && ws[2..] == k
        && cin == Some(ws[1] * groups)
        && cout % groups == 0
        && bd.is_none_or(|b| b.len() == cout)
        && (0..3).all(|a| xs[2 + a] + 2 * p[a] >= k[a] && s[a] > 0);
    if !ok {
        return Err(err(format!(
            "{CONV3D_OP}: input {xs:?} and weight {ws:?} do not fit kernel {k:?}, group {groups}"
        )));
    }
    let i = [xs[2], xs[3], xs[4]];
    let o: [usize; 3] = std::array::from_fn(|a| (i[a] + 2 * p[a] - k[a]) / s[a] + 1);
    let g = Geom {
        n: n.unwrap_or(0),
        cin: cin.unwrap_or(0),
        cout,
        groups,
        i,
        o,
        k,
        s,
        p,
    };
    let shape: Vec<i64> = [g.n, cout, o[0], o[1], o[2]]
        .iter()
        .map(|&d| d as i64)
        .collect();
    let mut out = ctx.output(0, shape)?.ok_or_else(missing)?;
    let y = out.try_extract_tensor_mut::<f32>()?.1;
    let par = OrtPool {
        ctx,
        threads,
        failed: std::sync::atomic::AtomicBool::new(false),
    };
    if bf16 {
        conv_fwd_bf16_into(&g, xd, wd, bd, y, &par, leaky);
    } else {
        conv_fwd_f32_into(&g, xd, wd, bd, y, &par, leaky);
    }
    if par.failed.into_inner() {
        return Err(err(format!(
            "{CONV3D_OP}: onnxruntime's parallel loop failed"
        )));
    }
    Ok(())
}

/// The upsampling operator; its loop runs on the session's intra-op pool of `threads` threads.
pub struct ConvUp3dOp {
    threads: usize,
}

impl ConvUp3dOp {
    /// The operator for sessions with `threads` intra-op threads.
    pub fn new(threads: usize) -> Self {
        ConvUp3dOp {
            threads: threads.max(1),
        }
    }
}

impl Operator for ConvUp3dOp {
    type Kernel<'attr> = BoxedKernel<'attr>;

    fn name(&self) -> &str {
        UP3D_OP
    }

    fn inputs(&self) -> impl IntoIterator<Item = OperatorInput> {
        conv_inputs()
    }

    fn outputs(&self) -> impl IntoIterator<Item = OperatorOutput> {
        [OperatorOutput::required(TensorElementType::Float32)]
    }

    fn create_kernel<'attr>(
        &self,
        kctx: &KernelContext<'attr>,
    ) -> ort::Result<Self::Kernel<'attr>> {
        let [k, p, s] = window_attrs(kctx)?;
        let op = three(kctx.get::<Vec<i64>>("output_padding"), 0, "output_padding")?;
        if (k, p, s, op) != ([3; 3], [1; 3], [2; 3], [1; 3]) {
            return Err(err(format!(
                "{UP3D_OP}: only kernel 3, stride 2, pads 1, output padding 1 (got {k:?}, {s:?}, {p:?}, {op:?})"
            )));
        }
        let threads = self.threads;
        Ok(Box::new(move |ctx: &ComputeContext| {
            compute_up(ctx, threads)
        }))
    }
}

/// One run of the upsampling kernel: checks the shapes, then convolves.
fn compute_up(ctx: &ComputeContext, threads: usize) -> ort::Result<()> {
    let missing = || err(format!("{UP3D_OP}: missing input"));
    let x = ctx.input(0)?.ok_or_else(missing)?;
    let w = ctx.input(1)?.ok_or_else(missing)?;
    let b = ctx.input(2)?;
    let (xs, xd) = x.try_extract_tensor::<f32>()?;
    let (ws, wd) = w.try_extract_tensor::<f32>()?;
    let bd = match &b {
        Some(b) => Some(b.try_extract_tensor::<f32>()?.1),
        None => None,
    };
    let dims: Vec<usize> = xs
        .iter()
        .chain(ws.iter())
        .map(|&d| usize::try_from(d).unwrap_or(0))
        .collect();
    let ok = xs.len() == 5
        && ws.len() == 5
        && dims[5] == dims[1]
        && dims[7..] == [3, 3, 3]
        && bd.is_none_or(|b| b.len() == dims[6]);
    if !ok {
        return Err(err(format!(
            "{UP3D_OP}: input {xs:?} and weight {ws:?} do not fit a [cin, cout, 3, 3, 3] kernel"
        )));
    }
    let g = UpGeom {
        n: dims[0],
        cin: dims[1],
        cout: dims[6],
        i: [dims[2], dims[3], dims[4]],
    };
    let shape: Vec<i64> = [g.n, g.cout, 2 * g.i[0], 2 * g.i[1], 2 * g.i[2]]
        .iter()
        .map(|&d| d as i64)
        .collect();
    let mut out = ctx.output(0, shape)?.ok_or_else(missing)?;
    let y = out.try_extract_tensor_mut::<f32>()?.1;
    let par = OrtPool {
        ctx,
        threads,
        failed: std::sync::atomic::AtomicBool::new(false),
    };
    conv_up_into(&g, xd, wd, bd, y, &par);
    if par.failed.into_inner() {
        return Err(err(format!(
            "{UP3D_OP}: onnxruntime's parallel loop failed"
        )));
    }
    Ok(())
}
