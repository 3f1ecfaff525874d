//! candle custom ops around the slice kernels. The three convolution ops (forward, data
//! gradient, weight gradient) are each other's gradients, so every `bwd` is built from the
//! same three ops and the graph stays differentiable however often it is differentiated.

use candle_core::{
    backend::BackendStorage, bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result,
    Shape, Tensor,
};
use cbem_conv::{self as engine, Elem, Geom};

/// Strides, padding and groups shared by a convolution and its gradients. `rank` is 4 for
/// NCHW (depth is 1 internally) and 5 for NCDHW.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct ConvCfg {
    pub s: [usize; 3],
    pub p: [usize; 3],
    pub groups: usize,
    pub rank: usize,
}

/// Element types with a `CpuStorage` variant.
trait Dt: Elem {
    fn get(s: &CpuStorage) -> Option<&Vec<Self>>;
}

impl Dt for f32 {
    fn get(s: &CpuStorage) -> Option<&Vec<Self>> {
        match s {
            CpuStorage::F32(v) => Some(v),
            _ => None,
        }
    }
}

impl Dt for f64 {
    fn get(s: &CpuStorage) -> Option<&Vec<Self>> {
        match s {
            CpuStorage::F64(v) => Some(v),
            _ => None,
        }
    }
}

fn slice<'a, T: Dt>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [T]> {
    let Some(v) = T::get(s) else {
        bail!(
            "cbem-kernels: {what} has dtype {:?}, expected the dtype of the first argument",
            s.dtype()
        )
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => bail!("cbem-kernels: {what} must be contiguous"),
    }
}

/// `[n, c, d, h, w]` of a rank-4 (depth 1) or rank-5 shape.
fn dims5(shape: &Shape, rank: usize, what: &str) -> Result<[usize; 5]> {
    let d = shape.dims();
    match (rank, d) {
        (4, &[n, c, h, w]) => Ok([n, c, 1, h, w]),
        (5, &[n, c, dd, h, w]) => Ok([n, c, dd, h, w]),
        _ => bail!("cbem-kernels: {what} must have rank {rank}, got shape {shape:?}"),
    }
}

fn out_shape(rank: usize, n: usize, c: usize, sp: [usize; 3]) -> Shape {
    if rank == 4 {
        Shape::from((n, c, sp[1], sp[2]))
    } else {
        Shape::from((n, c, sp[0], sp[1], sp[2]))
    }
}

/// Spatial dims `[d, h, w]` of a tensor of the configured rank.
pub(crate) fn spatial(t: &Tensor, rank: usize) -> Result<[usize; 3]> {
    let d = dims5(t.shape(), rank, "tensor")?;
    Ok([d[2], d[3], d[4]])
}

fn conv_out(i: usize, k: usize, s: usize, p: usize) -> Result<usize> {
    if i + 2 * p < k || s == 0 {
        bail!("cbem-kernels: kernel {k} larger than padded input {i}+2*{p} (or stride 0)")
    }
    Ok((i + 2 * p - k) / s + 1)
}

impl ConvCfg {
    fn geom(&self, x: [usize; 5], w: [usize; 5], o: Option<[usize; 3]>) -> Result<Geom> {
        let [n, cin, id, ih, iw] = x;
        let [cout, cin_g, kd, kh, kw] = w;
        let g = self.groups;
        if g == 0 || cin_g * g != cin || cout % g != 0 {
            bail!("cbem-kernels: channels in={cin} out={cout} weight-in={cin_g} do not fit groups={g}")
        }
        let i = [id, ih, iw];
        let k = [kd, kh, kw];
        let mut oo = [0; 3];
        for a in 0..3 {
            oo[a] = conv_out(i[a], k[a], self.s[a], self.p[a])?;
        }
        if let Some(o) = o {
            if o != oo {
                bail!(
                    "cbem-kernels: output size {o:?} does not match input {i:?} (expected {oo:?})"
                )
            }
        }
        Ok(Geom {
            n,
            cin,
            cout,
            groups: g,
            i,
            o: oo,
            k,
            s: self.s,
            p: self.p,
        })
    }
}

fn contig(t: &Tensor) -> Result<Tensor> {
    t.contiguous()
}

/// `y = conv(x, w) + b`.
pub(crate) fn fwd_t(cfg: ConvCfg, x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    fwd_act(cfg, x, w, b, false)
}

/// `y = conv(x, w) + b`, followed by a ReLU when `relu` is set: one graph node instead of two
/// saves candle's per-node gradient bookkeeping (a zeroed buffer and an add per node).
pub(crate) fn fwd_act(
    cfg: ConvCfg,
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    relu: bool,
) -> Result<Tensor> {
    let op = ConvFwd { cfg, relu };
    match b {
        None => contig(x)?.apply_op2(&contig(w)?, op),
        Some(b) => contig(x)?.apply_op3(&contig(w)?, &contig(b)?, op),
    }
}

/// `dx` of `conv(x, w)` for a given `dy`, with `x` of spatial size `isp`; plus `b` per
/// x-channel. This is also the transposed convolution.
pub(crate) fn data_t(
    cfg: ConvCfg,
    isp: [usize; 3],
    dy: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
) -> Result<Tensor> {
    let op = ConvBwdData { cfg, isp };
    match b {
        None => contig(dy)?.apply_op2(&contig(w)?, op),
        Some(b) => contig(dy)?.apply_op3(&contig(w)?, &contig(b)?, op),
    }
}

/// `dw` of `conv(x, w)` for a given `dy`, with kernel size `k`.
pub(crate) fn weight_t(cfg: ConvCfg, k: [usize; 3], x: &Tensor, dy: &Tensor) -> Result<Tensor> {
    contig(x)?.apply_op2(&contig(dy)?, ConvBwdWeight { cfg, k })
}

/// `db` (sum over batch and space) of a bias added per channel.
pub(crate) fn bias_t(rank: usize, dy: &Tensor) -> Result<Tensor> {
    contig(dy)?.apply_op1(BiasGrad { rank })
}

macro_rules! dispatch {
    ($s:expr, $f:ident, $($args:expr),*) => {
        match $s {
            CpuStorage::F32(_) => CpuStorage::F32($f::<f32>($($args),*)?),
            CpuStorage::F64(_) => CpuStorage::F64($f::<f64>($($args),*)?),
            s => bail!("cbem-kernels: unsupported dtype {:?} (f32 and f64 only)", s.dtype()),
        }
    };
}

type Arg<'a> = (&'a CpuStorage, &'a Layout);

struct ConvFwd {
    cfg: ConvCfg,
    relu: bool,
}

impl ConvFwd {
    fn run(&self, x: Arg, w: Arg, b: Option<Arg>) -> Result<(CpuStorage, Shape)> {
        let r = self.cfg.rank;
        let g = self.cfg.geom(
            dims5(x.1.shape(), r, "input")?,
            dims5(w.1.shape(), r, "weight")?,
            None,
        )?;
        if let Some(b) = b {
            if b.1.shape().dims() != [g.cout] {
                bail!(
                    "cbem-kernels: bias must be [{}], got {:?}",
                    g.cout,
                    b.1.shape()
                )
            }
        }
        fn go<T: Dt>(g: &Geom, x: Arg, w: Arg, b: Option<Arg>) -> Result<Vec<T>> {
            let bs = match b {
                Some(b) => Some(slice::<T>(b.0, b.1, "bias")?),
                None => None,
            };
            Ok(engine::conv_fwd(
                g,
                slice(x.0, x.1, "input")?,
                slice(w.0, w.1, "weight")?,
                bs,
            ))
        }
        let mut st = dispatch!(x.0, go, &g, x, w, b);
        if self.relu {
            match &mut st {
                CpuStorage::F32(v) => crate::pointwise::relu_in_place(v),
                CpuStorage::F64(v) => crate::pointwise::relu_in_place(v),
                _ => unreachable!("dispatch only yields f32/f64"),
            }
        }
        Ok((st, out_shape(r, g.n, g.cout, g.o)))
    }

    /// The upstream gradient with the fused ReLU's mask applied.
    fn masked(&self, res: &Tensor, gr: &Tensor) -> Result<Tensor> {
        if self.relu {
            crate::pointwise::relu_grad(gr, res)
        } else {
            Ok(gr.clone())
        }
    }

    fn grads(
        &self,
        x: &Tensor,
        w: &Tensor,
        gr: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let r = self.cfg.rank;
        let dx = if x.track_op() {
            Some(data_t(self.cfg, spatial(x, r)?, gr, w, None)?)
        } else {
            None
        };
        let dw = if w.track_op() {
            Some(weight_t(self.cfg, spatial(w, r)?, x, gr)?)
        } else {
            None
        };
        Ok((dx, dw))
    }
}

impl CustomOp2 for ConvFwd {
    fn name(&self) -> &'static str {
        "cbem-conv"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.run((s1, l1), (s2, l2), None)
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        res: &Tensor,
        gr: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        self.grads(x, w, &self.masked(res, gr)?)
    }
}

impl CustomOp3 for ConvFwd {
    fn name(&self) -> &'static str {
        "cbem-conv-bias"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.run((s1, l1), (s2, l2), Some((s3, l3)))
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        res: &Tensor,
        gr: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let gr = &self.masked(res, gr)?;
        let (dx, dw) = self.grads(x, w, gr)?;
        let db = if b.track_op() {
            Some(bias_t(self.cfg.rank, gr)?)
        } else {
            None
        };
        Ok((dx, dw, db))
    }
}

struct ConvBwdData {
    cfg: ConvCfg,
    isp: [usize; 3],
}

impl ConvBwdData {
    fn run(&self, dy: Arg, w: Arg, b: Option<Arg>) -> Result<(CpuStorage, Shape)> {
        let r = self.cfg.rank;
        let [n, cout, od, oh, ow] = dims5(dy.1.shape(), r, "grad/input")?;
        let wd = dims5(w.1.shape(), r, "weight")?;
        if wd[0] != cout {
            bail!(
                "cbem-kernels: weight {:?} does not match {cout} channels of {:?}",
                w.1.shape(),
                dy.1.shape()
            )
        }
        let cin = wd[1] * self.cfg.groups;
        let [d, h, ww] = self.isp;
        let g = self.cfg.geom([n, cin, d, h, ww], wd, Some([od, oh, ow]))?;
        if let Some(b) = b {
            if b.1.shape().dims() != [g.cin] {
                bail!(
                    "cbem-kernels: bias must be [{}], got {:?}",
                    g.cin,
                    b.1.shape()
                )
            }
        }
        fn go<T: Dt>(g: &Geom, dy: Arg, w: Arg, b: Option<Arg>) -> Result<Vec<T>> {
            let bs = match b {
                Some(b) => Some(slice::<T>(b.0, b.1, "bias")?),
                None => None,
            };
            Ok(engine::conv_bwd_data(
                g,
                slice(dy.0, dy.1, "grad/input")?,
                slice(w.0, w.1, "weight")?,
                bs,
            ))
        }
        let st = dispatch!(dy.0, go, &g, dy, w, b);
        Ok((st, out_shape(r, g.n, g.cin, g.i)))
    }

    fn grads(
        &self,
        dy: &Tensor,
        w: &Tensor,
        gr: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let r = self.cfg.rank;
        let ddy = if dy.track_op() {
            Some(fwd_t(self.cfg, gr, w, None)?)
        } else {
            None
        };
        let dw = if w.track_op() {
            Some(weight_t(self.cfg, spatial(w, r)?, gr, dy)?)
        } else {
            None
        };
        Ok((ddy, dw))
    }
}

impl CustomOp2 for ConvBwdData {
    fn name(&self) -> &'static str {
        "cbem-conv-transpose"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.run((s1, l1), (s2, l2), None)
    }
    fn bwd(
        &self,
        dy: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        gr: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        self.grads(dy, w, gr)
    }
}

impl CustomOp3 for ConvBwdData {
    fn name(&self) -> &'static str {
        "cbem-conv-transpose-bias"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.run((s1, l1), (s2, l2), Some((s3, l3)))
    }
    fn bwd(
        &self,
        dy: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        gr: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (ddy, dw) = self.grads(dy, w, gr)?;
        let db = if b.track_op() {
            Some(bias_t(self.cfg.rank, gr)?)
        } else {
            None
        };
        Ok((ddy, dw, db))
    }
}

struct ConvBwdWeight {
    cfg: ConvCfg,
    k: [usize; 3],
}

impl CustomOp2 for ConvBwdWeight {
    fn name(&self) -> &'static str {
        "cbem-conv-weight-grad"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let r = self.cfg.rank;
        let xd = dims5(l1.shape(), r, "input")?;
        let [n, cout, od, oh, ow] = dims5(l2.shape(), r, "grad")?;
        if n != xd[0] {
            bail!(
                "cbem-kernels: batch of input {:?} and grad {:?} differ",
                l1.shape(),
                l2.shape()
            )
        }
        let cin_g = xd[1] / self.cfg.groups.max(1);
        let [kd, kh, kw] = self.k;
        let g = self
            .cfg
            .geom(xd, [cout, cin_g, kd, kh, kw], Some([od, oh, ow]))?;
        fn go<T: Dt>(g: &Geom, x: Arg, dy: Arg) -> Result<Vec<T>> {
            Ok(engine::conv_bwd_weight(
                g,
                slice(x.0, x.1, "input")?,
                slice(dy.0, dy.1, "grad")?,
            ))
        }
        let st = dispatch!(s1, go, &g, (s1, l1), (s2, l2));
        let shape = if r == 4 {
            Shape::from((cout, cin_g, kh, kw))
        } else {
            Shape::from((cout, cin_g, kd, kh, kw))
        };
        Ok((st, shape))
    }
    fn bwd(
        &self,
        x: &Tensor,
        dy: &Tensor,
        _res: &Tensor,
        gr: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let r = self.cfg.rank;
        let dx = if x.track_op() {
            Some(data_t(self.cfg, spatial(x, r)?, dy, gr, None)?)
        } else {
            None
        };
        let ddy = if dy.track_op() {
            Some(fwd_t(self.cfg, x, gr, None)?)
        } else {
            None
        };
        Ok((dx, ddy))
    }
}

struct BiasGrad {
    rank: usize,
}

impl CustomOp1 for BiasGrad {
    fn name(&self) -> &'static str {
        "cbem-bias-grad"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let [n, c, d, h, w] = dims5(l.shape(), self.rank, "grad")?;
        fn go<T: Dt>(n: usize, c: usize, sp: usize, s: &CpuStorage, l: &Layout) -> Result<Vec<T>> {
            Ok(engine::bias_grad(n, c, sp, slice(s, l, "grad")?))
        }
        let st = dispatch!(s, go, n, c, d * h * w, s, l);
        Ok((st, Shape::from(c)))
    }
    fn bwd(&self, arg: &Tensor, _res: &Tensor, gr: &Tensor) -> Result<Option<Tensor>> {
        let mut dims = vec![1; arg.rank()];
        dims[1] = gr.elem_count();
        Ok(Some(gr.reshape(dims)?.broadcast_as(arg.shape())?))
    }
}
