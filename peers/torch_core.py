#!/usr/bin/env python3
"""Benchmark-only peer: the project's core network (the cascade of docs/DESIGN.md §3) in PyTorch.

It loads an exported model folder's `core.safetensors` and `model.json` (weight names are the
VarBuilder paths, so no mapping table exists) and runs the same network with the settings a
PyTorch CPU user would pick: inference mode (no autograd), oneDNN convolutions, channels-last 3-D
memory format where it pays. It is the measuring stick of the runner and of `cbem train`: NOT part
of the Rust build or runtime, and nothing in the project imports or calls it.

    bash scripts/setup-peers.sh --torch
    .peers-venv/bin/python peers/torch_core.py parity  --model models/default [--size 256]
    .peers-venv/bin/python peers/torch_core.py bench   --model models/default --size 1024
    .peers-venv/bin/python peers/torch_core.py train   --model models/default --crop 128 --batch 4
    .peers-venv/bin/python peers/torch_core.py flops   --model models/default --size 512
    .peers-venv/bin/python peers/torch_core.py seeded  --model models/default --data DIR

`parity` feeds one pair (samples/city-c, centre crop) to this network and to onnxruntime running
the folder's `core.onnx`, and prints the largest disparity difference (pass: <= 1e-3 px).
`bench` prints the median inference seconds (and s/Mpx) of each memory format; `train` times one
training step of the unsupervised loss of docs/DESIGN.md §4 (same crop, batch, loss terms, Adam)
as `cbem bench --presets small` does for candle; `flops` counts the convolution FLOPs per Mpx
(torch.utils.flop_counter), from which a benchmark gets an engine's effective GFLOP/s;
`seeded` measures, on US3D-layout pairs with ground truth, a cheaper 2x pass of the two-scale
run (the last stage alone, seeded by the 1x run) against the full one.
Every command prints one JSON object on stdout.
"""
import argparse
import json
import os
import statistics
import struct
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

LEAKY = 0.1  # ModelConfig::LEAKY
STD_EPS = 1e-3  # cbem_core::contract::STD_EPS
SIZE_MULTIPLE = 32  # cbem_core::contract::CORE_SIZE_MULTIPLE
STAGE1_SCALE = 8  # ModelConfig::STAGE1_SCALE
PARITY_TOL_PX = 1e-3  # the target for "same disparity as onnxruntime"

_DTYPES = {"F32": np.float32, "F64": np.float64, "I64": np.int64, "U32": np.uint32}


def load_safetensors(path):
    """The tensors of a safetensors file as float32 torch tensors, by name."""
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
        data = f.read()
    out = {}
    for name, meta in header.items():
        if name == "__metadata__":
            continue
        a, b = meta["data_offsets"]
        arr = np.frombuffer(data[a:b], dtype=_DTYPES[meta["dtype"]]).reshape(meta["shape"])
        out[name] = torch.from_numpy(arr.astype(np.float32))
    return out


def leaky(x):
    return F.leaky_relu(x, LEAKY)


def standardize(x):
    mean = x.mean(dim=(2, 3), keepdim=True)
    xc = x - mean
    sd = xc.square().mean(dim=(2, 3), keepdim=True).sqrt()
    return xc / (sd + STD_EPS)


def l2_normalize(x):
    return x / ((x.square().sum(1, keepdim=True) + 1e-12).sqrt() + 1e-6)


def up_bilinear(x, f):
    return F.interpolate(x, scale_factor=f, mode="bilinear", align_corners=False)


def shift_x(x, s):
    """out[..., x] = in[..., x - s], zeros where that falls outside (ops::shift_x)."""
    if s == 0:
        return x
    w = x.shape[-1]
    if abs(s) >= w:
        return torch.zeros_like(x)
    return F.pad(x[..., : w - s], (s, 0)) if s > 0 else F.pad(x[..., -s:], (0, -s))


def soft_argmin(cost, hyps):
    """Softmax of -cost over dim 1; mean and standard deviation of `hyps` (broadcastable)."""
    p = torch.softmax(-cost, 1)
    d = (p * hyps).sum(1, keepdim=True)
    sigma = ((p * (hyps - d).square()).sum(1, keepdim=True) + 1e-6).sqrt()
    return d, sigma


def warp_features(f, disp):
    """f [B,C,H,W] sampled at x - disp[B,N,H,W] with linear taps and zero padding -> [B,C,N,H,W].

    The same gather as the ONNX graph (docs/DESIGN.md §7): flat pixel indices into channels-last
    features, so each index copies C floats.
    """
    b, c, h, w = f.shape
    xs = torch.arange(w, dtype=disp.dtype).view(1, 1, 1, w)
    pos = xs - disp
    x0 = pos.detach().floor()
    frac = pos - x0
    x1 = x0 + 1
    x0c, x1c = x0.clamp(0, w - 1), x1.clamp(0, w - 1)
    w0 = (1 - frac) * (x0 == x0c).to(f.dtype)
    w1 = frac * (x1 == x1c).to(f.dtype)
    base = (torch.arange(b).view(b, 1, 1, 1) * h + torch.arange(h).view(1, 1, h, 1)) * w
    flat = f.permute(0, 2, 3, 1).reshape(b * h * w, c)
    g0 = flat[(base + x0c.long()).reshape(-1)].view(*disp.shape, c)
    g1 = flat[(base + x1c.long()).reshape(-1)].view(*disp.shape, c)
    out = g0 * w0.unsqueeze(-1) + g1 * w1.unsqueeze(-1)
    return out.permute(0, 4, 1, 2, 3)


def warp_x(img, disp):
    """Image [B,C,H,W] sampled at x - disp[B,1,H,W] (ops::warp_x): values and the inside mask."""
    b, c, h, w = img.shape
    xs = torch.arange(w, dtype=disp.dtype).view(1, 1, 1, w)
    pos = xs - disp
    pc = pos.detach()
    x0 = pc.floor()
    frac = pos - x0
    i0 = x0.clamp(0, w - 1).long().expand(b, c, h, w)
    i1 = (x0 + 1).clamp(0, w - 1).long().expand(b, c, h, w)
    g0 = img.gather(3, i0)
    g1 = img.gather(3, i1)
    inside = ((pc >= 0) & (pc <= w - 1)).to(img.dtype)
    return g0 + (g1 - g0) * frac, inside


class CoreNet(torch.nn.Module):
    """The cascade of cbem_nn::model::CoreModel with weights by their VarBuilder path."""

    def __init__(self, cfg, weights):
        super().__init__()
        self.cfg = cfg
        self.refine_cfg = cfg.get("refine") or []  # a single-stage model has none
        self.names = sorted(weights)
        for k in self.names:
            self.register_parameter(k.replace(".", "__"), torch.nn.Parameter(weights[k].clone()))

    def w(self, name):
        return getattr(self, name.replace(".", "__"))

    def conv(self, x, path, stride=1):
        wt = self.w(path + ".weight")
        pad = wt.shape[-1] // 2
        fn = F.conv2d if wt.dim() == 4 else F.conv3d
        return fn(x, wt, self.w(path + ".bias"), stride=stride, padding=pad)

    def up_conv(self, x, path):
        wt = self.w(path + ".weight")
        fn = F.conv_transpose2d if wt.dim() == 4 else F.conv_transpose3d
        return fn(x, wt, self.w(path + ".bias"), stride=2, padding=1, output_padding=1)

    def hourglass(self, x, p):
        c2 = leaky(self.conv(leaky(self.conv(x, p + ".down1", 2)), p + ".conv2"))
        c4 = leaky(self.conv(leaky(self.conv(c2, p + ".down3", 2)), p + ".conv4"))
        c5 = leaky(self.up_conv(c4, p + ".up5") + self.conv(c2, p + ".redir2"))
        return leaky(self.up_conv(c5, p + ".up6") + self.conv(x, p + ".redir1"))

    def features(self, x):
        skips, h = [], x
        for i in range(4):
            h = leaky(self.conv(leaky(self.conv(h, f"feat.enc{i}.down", 2)), f"feat.enc{i}.conv"))
            skips.append(h)
        u = leaky(self.conv(F.interpolate(skips[3], scale_factor=2, mode="nearest"), "feat.up16"))
        f = leaky(self.conv(torch.cat([u, skips[2]], 1), "feat.fuse8"))
        out = [(l2_normalize(self.conv(f, "feat.gwc")), self.conv(f, "feat.concat"))]
        for i in range(len(self.refine_cfg)):
            s = STAGE1_SCALE >> (i + 1)
            up = F.interpolate(f, scale_factor=2, mode="nearest")
            u = leaky(self.conv(up, f"feat.up{2 * s}"))
            f = leaky(self.conv(torch.cat([u, skips[1 - i]], 1), f"feat.fuse{s}"))
            out.append((l2_normalize(self.conv(f, f"feat.gwc{s}")), self.conv(f, f"feat.concat{s}")))
        return out

    def agg1(self, v):
        h = leaky(self.conv(leaky(self.conv(v, "agg1.stem0")), "agg1.stem1"))
        for i in range(self.cfg["agg_blocks"]):
            r = self.conv(leaky(self.conv(h, f"agg1.res{i}.a")), f"agg1.res{i}.b")
            h = leaky(h + r)
        return self.conv(leaky(self.conv(h, "agg1.head0")), "agg1.head1").squeeze(1)

    def agg_refine(self, v, k, rc):
        p = f"agg{k}"
        h0 = leaky(self.conv(v, p + ".stem0"))
        h = leaky(h0 + self.conv(leaky(self.conv(h0, p + ".res0.a")), p + ".res0.b"))
        d = v.shape[2]
        pd = (4 - d % 4) % 4 if rc["hourglasses"] > 0 else 0
        if pd:
            h = F.pad(h, (0, 0, 0, 0, 0, pd))
        for i in range(rc["hourglasses"]):
            h = self.hourglass(h, f"{p}.hg{i}")
        if pd:
            h = h[:, :, :d]
        return self.conv(leaky(self.conv(h, p + ".head0")), p + ".head1").squeeze(1)

    def hypotheses(self, d, sigma, k, n, lim):
        s = self.w(f"range{k}.s").view(1, 1, 1, 1)
        eps = self.w(f"range{k}.eps").view(1, 1, 1, 1)
        half = sigma * (s + 1) + eps
        lo = up_bilinear(d - half, 2) * 2
        hi = up_bilinear(d + half, 2) * 2
        c = (lo + hi) * 0.5
        hw = ((hi - lo) * 0.5).clamp(min=(n - 1) * 0.5)
        lo, hi = c - hw, c + hw
        shift = F.relu(-lo - lim) - F.relu(hi - lim)
        lo = (lo + shift).clamp(-lim, lim)
        hi = (hi + shift).clamp(-lim, lim)
        ks = torch.arange(n, dtype=d.dtype).view(1, n, 1, 1) / (n - 1)
        return lo + (hi - lo) * ks

    def refine(self, i, fl, fr, d, sigma):
        rc = self.refine_cfg[i]
        k, scale = i + 2, STAGE1_SCALE >> (i + 1)
        lim = self.cfg["dmax"] / scale
        n = rc["hypotheses"]
        hyps = self.hypotheses(d, sigma, k, n, lim)
        cg, g = rc["gwc_channels"], rc["groups"]
        wg = warp_features(fr[0], hyps)
        wc = warp_features(fr[1], hyps)
        b, _, dn, h, w = wg.shape
        gc = (fl[0].unsqueeze(2) * wg).view(b, g, cg // g, dn, h, w).mean(2)
        cl = fl[1].unsqueeze(2).expand(-1, -1, dn, -1, -1)
        v = torch.cat([gc, cl, wc, (hyps / lim).unsqueeze(1)], 1)
        if self.memory_format is not None:
            v = v.contiguous(memory_format=self.memory_format)
        return soft_argmin(self.agg_refine(v, k, rc), hyps)

    memory_format = None

    @staticmethod
    def padded(x):
        """Standardised and replicate-padded to the graph's size multiple."""
        x = standardize(x)
        return F.pad(
            x, (0, (-x.shape[3]) % SIZE_MULTIPLE, 0, (-x.shape[2]) % SIZE_MULTIPLE), mode="replicate"
        )

    def forward_last_seeded(self, left, right, d, sigma):
        """The last refinement stage alone, seeded with (d, sigma) at the previous stage's
        resolution and units, as a cascade's own earlier stages would feed it: the disparity at
        input size."""
        h, w = left.shape[2:]
        fls, frs = self.features(self.padded(left)), self.features(self.padded(right))
        i = len(self.refine_cfg) - 1
        d, _ = self.refine(i, fls[i + 1], frs[i + 1], d, sigma)
        f = STAGE1_SCALE >> (i + 1)
        return up_bilinear(d * f, f)[:, :, :h, :w]

    def forward(self, left, right, native=None):
        """Intensity images [B,1,H,W] in [0,1] -> per-stage (disparity, sigma) at input size;
        with a list `native`, each stage's (d, sigma) at its own resolution is appended to it."""
        h, w = left.shape[2:]
        lp, rp = self.padded(left), self.padded(right)
        fls, frs = self.features(lp), self.features(rp)
        (gl, cl), (gr, cr) = fls[0], frs[0]
        nd = int(round(2 * self.cfg["dmax"] / STAGE1_SCALE))
        shifts = [k - nd // 2 for k in range(nd)]
        groups = self.cfg["groups"]
        slices = []
        for s in shifts:
            b, c, hh, ww = gl.shape
            gc = (gl * shift_x(gr, s)).view(b, groups, c // groups, hh, ww).mean(2)
            slices.append(torch.cat([gc, cl, shift_x(cr, s)], 1))
        v = torch.stack(slices, 2)
        if self.memory_format is not None:
            v = v.contiguous(memory_format=self.memory_format)
        hyps = torch.tensor(shifts, dtype=left.dtype).view(1, nd, 1, 1)
        d, sigma = soft_argmin(self.agg1(v), hyps)
        native = [] if native is None else native
        native.append((d, sigma))
        stages = []

        def full(d, sigma, f):
            return (up_bilinear(d * f, f)[:, :, :h, :w], (up_bilinear(sigma, f) * f)[:, :, :h, :w])

        f = STAGE1_SCALE
        stages.append(full(d, sigma, f))
        for i in range(len(self.refine_cfg)):
            d, sigma = self.refine(i, fls[i + 1], frs[i + 1], d, sigma)
            native.append((d, sigma))
            f //= 2
            stages.append(full(d, sigma, f))
        if self.cfg.get("full_refine"):
            up = up_bilinear(d * f, f)
            x = torch.cat([up / self.cfg["dmax"], lp], 1)
            t = self.hourglass(leaky(self.conv(x, "full.stem")), "full.hg")
            stages.append(((up + self.conv(t, "full.head"))[:, :, :h, :w], stages[-1][1]))
        return stages


def load_model(folder):
    with open(os.path.join(folder, "model.json")) as f:
        card = json.load(f)
    cfg = card["config"]["model"]
    return CoreNet(cfg, load_safetensors(os.path.join(folder, "core.safetensors"))), card


INPUT = {"what": None}  # which input the last sample_pair gave, reported in every JSON line


def sample_pair(size, seed=0):
    """A centre crop of the bundled samples/city-c pair as intensity in [0, 1] (the runner's input
    convention: mean of the first three bands over the full scale), mirrored up to `size` when
    the sample is smaller; seeded noise where the sample cannot be read. INPUT says which."""
    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "samples", "city-c")
    try:
        import tifffile

        names = sorted(n for n in os.listdir(root) if n.endswith("_LEFT_RGB.tif"))
        lt = tifffile.imread(os.path.join(root, names[0]))
        rt = tifffile.imread(os.path.join(root, names[0].replace("_LEFT_", "_RIGHT_")))
        conv = lambda a: (a[..., :3].mean(-1) if a.ndim == 3 else a).astype(np.float32) / 255.0
        lt, rt = conv(lt), conv(rt)
        h, w = lt.shape
        if size <= min(h, w):
            y, x = (h - size) // 2, (w - size) // 2
            lt, rt = lt[y : y + size, x : x + size], rt[y : y + size, x : x + size]
            INPUT["what"] = f"samples/city-c/{names[0]} centre crop"
            return lt[None, None].copy(), rt[None, None].copy()
        reps = -(-size // min(h, w)) + 1
        tile = lambda a: np.pad(a, ((0, reps * h - h), (0, reps * w - w)), mode="reflect")[:size, :size]
        INPUT["what"] = f"samples/city-c/{names[0]} mirrored"
        return tile(lt)[None, None].copy(), tile(rt)[None, None].copy()
    except (ImportError, OSError, IndexError):
        INPUT["what"] = f"noise (seed {seed}): the sample pair could not be read"
        rng = np.random.default_rng(seed)
        lt = rng.random((1, 1, size, size), dtype=np.float32)
        return lt, np.roll(lt, 3, axis=3).copy()


def cmd_parity(a):
    model, _ = load_model(a.model)
    model.eval()
    l, r = sample_pair(a.size)
    with torch.inference_mode():
        d_t = model(torch.from_numpy(l), torch.from_numpy(r))[-1][0].numpy()
    sess = ort_session(a.model, a.threads)
    d_o = sess.run(["disparity"], {"left": l, "right": r})[0]
    diff = np.abs(d_t - d_o)
    res = {
        "size": a.size,
        "input": INPUT["what"],
        "max_abs_diff_px": float(diff.max()),
        "mean_abs_diff_px": float(diff.mean()),
        "tolerance_px": PARITY_TOL_PX,
        "pass": bool(diff.max() <= PARITY_TOL_PX),
    }
    print(json.dumps(res))
    return 0 if res["pass"] else 1


def timed(fn, reps):
    fn()  # warm-up: oneDNN primitive creation and allocator growth
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def ort_session(model_dir, threads):
    """onnxruntime on the folder's core.onnx with the runner's session settings (ort/engine.rs:
    intra-op threads, no memory pattern, full graph optimisation)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.enable_mem_pattern = False
    so.log_severity_level = 3  # the stats initializers-as-inputs warning is by design
    path = os.path.join(model_dir, "core.onnx")
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def conv_flops(model, l, r):
    from torch.utils.flop_counter import FlopCounterMode

    fc = FlopCounterMode(display=False)
    with torch.inference_mode(), fc:
        model(l, r)
    return fc.get_total_flops()


def cmd_bench(a):
    """Median seconds of this network (each memory format) and of onnxruntime on core.onnx, on the
    same input and thread count, with the effective GFLOP/s of each (convolution FLOPs / time)."""
    model, _ = load_model(a.model)
    model.eval()
    ln, rn = sample_pair(a.size)
    l, r = torch.from_numpy(ln), torch.from_numpy(rn)
    mpx = a.size * a.size / 1e6
    gflop = conv_flops(model, l, r) / 1e9
    out = {"size": a.size, "input": INPUT["what"], "threads": torch.get_num_threads()}
    out["torch"] = torch.__version__
    out["gflop_per_mpx"] = gflop / mpx

    def entry(s):
        return {"seconds": s, "s_per_mpx": s / mpx, "gflop_per_s": gflop / s}

    for name, fmt in (("torch_contiguous", None), ("torch_channels_last_3d", torch.channels_last_3d)):
        model.memory_format = fmt
        with torch.inference_mode():
            out[name] = entry(timed(lambda: model(l, r), a.reps))
    sess = ort_session(a.model, a.threads)
    out["onnxruntime"] = entry(timed(lambda: sess.run(["disparity"], {"left": ln, "right": rn}), a.reps))
    best = min(("torch_contiguous", "torch_channels_last_3d"), key=lambda k: out[k]["seconds"])
    out["torch_best"] = best
    out["onnxruntime_vs_torch_best"] = out["onnxruntime"]["seconds"] / out[best]["seconds"]
    print(json.dumps(out))
    return 0


def unsupervised_loss(model, l, r, stages, back):
    """The cascade loss of cbem_nn::loss::cascade with the `small` preset's settings: appearance
    (SSIM + L1) on the 1, 1/2, 1/4, 1/8 pyramid, census 0.01, smoothness 1.0 on d / dmax, stage
    weights 0.5 / 1 / 2 and the forward-backward occlusion mask (tau 5 / 2 / 1)."""
    dmax = model.cfg["dmax"]
    ls, rs = standardize(l) * 0.2 + 0.5, standardize(r) * 0.2 + 0.5
    total = 0.0
    for i, ((d, _), dr) in enumerate(zip(stages, back)):
        dl = d.detach()
        dr_at, inside = warp_x(dr, dl)
        mask = ((dl - dr_at).square() < (5.0, 2.0, 1.0)[i]).to(d.dtype) * inside
        ap, n = 0.0, 0
        for f in (1, 2, 4, 8):
            lf, rf = (F.avg_pool2d(x, f) if f > 1 else x for x in (ls, rs))
            df = (F.avg_pool2d(d, f) if f > 1 else d) / f
            mf = F.avg_pool2d(mask, f) if f > 1 else mask
            wr, ins = warp_x(rf, df)
            a_map = 0.85 * dssim(lf, wr) + 0.15 * (lf - wr).abs()
            m = ins * mf
            ap = ap + (a_map * m).sum() / (m.sum() + 1e-6)
            n += 1
        term = ap / n + smoothness(d, ls, dmax) + 0.01 * census(l, r, d, mask)
        total = total + (0.5, 1.0, 2.0)[i] * term
    return total


def dssim(x, y):
    pool = lambda t: F.avg_pool2d(F.pad(t, (1, 1, 1, 1), mode="reflect"), 3, 1)
    mx, my = pool(x), pool(y)
    sx, sy, sxy = pool(x * x) - mx * mx, pool(y * y) - my * my, pool(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    ssim = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sx + sy + c2))
    return ((1 - ssim) / 2).clamp(0, 1)


def smoothness(d, img, dmax):
    d = d / dmax
    ddx, ddy = (d[..., 1:] - d[..., :-1]).abs(), (d[..., 1:, :] - d[..., :-1, :]).abs()
    wx = torch.exp(-10 * (img[..., 1:] - img[..., :-1]).abs())
    wy = torch.exp(-10 * (img[..., 1:, :] - img[..., :-1, :]).abs())
    return (ddx * wx).mean() + (ddy * wy).mean()


_CENSUS_W = None


def census(l, r, d, valid):
    global _CENSUS_W
    k, rad = 7, 3
    if _CENSUS_W is None:
        wt = torch.zeros(k * k, 1, k, k)
        for t in range(k * k):
            wt[t, 0, t // k, t % k] += 1
            wt[t, 0, rad, rad] -= 1
        _CENSUS_W = wt
    tr = lambda g: (lambda dd: dd / (dd.square() + 0.81).sqrt())(F.conv2d(g, _CENSUS_W, padding=rad))
    lg, rg = standardize(l) * 51 + 127.5, standardize(r) * 51 + 127.5
    wr, inside = warp_x(rg, d)
    dt = (tr(lg) - tr(wr)).square()
    pen = ((dt / (dt + 0.1)).sum(1, keepdim=True).square() + 1e-6).pow(0.45)
    border = torch.zeros_like(inside)
    border[..., rad:-rad, rad:-rad] = 1
    eroded = 1 - F.max_pool2d(F.pad(1 - inside, (rad,) * 4), k, 1)
    m = eroded * border * valid
    return (pen * m).sum() / (m.sum() + 1e-6)


def cmd_train(a):
    model, _ = load_model(a.model)
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    g = torch.Generator().manual_seed(0)
    l = torch.rand(a.batch, 1, a.crop, a.crop, generator=g)
    r = torch.rand(a.batch, 1, a.crop, a.crop, generator=g)

    def step():
        with torch.no_grad():  # the right view's pass only feeds the mask, as in cbem train
            back = [torch.flip(s[0], [3]) for s in model(torch.flip(r, [3]), torch.flip(l, [3]))]
        loss = unsupervised_loss(model, l, r, model(l, r), back)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    s = timed(step, a.iters)
    print(json.dumps({"crop": a.crop, "batch": a.batch, "threads": torch.get_num_threads(), "step": s}))
    return 0


def cmd_seeded(a):
    """EPE of a cheaper 2x pass: the last stage alone on the 2x-upsampled views, seeded with the
    1x run's last-stage (d, sigma). For a three-stage cascade that output lies at 1/2 of the 1x
    input, which is 1/4 of the 2x input, in the same pixel units: exactly the resolution and
    units the 2x run's own stage 2 would hand to its stage 3. Compared with the 1x run and the
    full 2x pass (bicubic 2x up, 2x2 mean down and halved, as the runner's two-scale run does),
    each candidate alone, before any fusion."""
    import glob

    import tifffile

    model, _ = load_model(a.model)
    if len(model.refine_cfg) < 1:
        print("torch_core: seeded needs a cascade with a refinement stage", file=sys.stderr)
        return 2
    model.eval()
    names = sorted(glob.glob(os.path.join(a.data, "*_LEFT_RGB.tif")))[: a.pairs]
    if not names:
        print(f"torch_core: no *_LEFT_RGB.tif pairs in {a.data}", file=sys.stderr)
        return 2
    up2 = lambda x: F.interpolate(x, scale_factor=2, mode="bicubic", align_corners=False).clamp(0, 1)
    down2 = lambda d: F.avg_pool2d(d, 2) / 2

    def read(path):
        im = tifffile.imread(path)
        full = 65535.0 if im.dtype == np.uint16 else 255.0
        im = (im[..., :3].mean(-1) if im.ndim == 3 else im).astype(np.float32) / full
        return torch.from_numpy(im)[None, None]

    rows = []
    with torch.inference_mode():
        for p in names:
            l, r = read(p), read(p.replace("_LEFT_RGB", "_RIGHT_RGB"))
            gt = tifffile.imread(p.replace("_LEFT_RGB", "_LEFT_DSP")).astype(np.float32)
            ok = np.isfinite(gt) & (gt > -998)
            epe = lambda d: float(np.abs(d[0, 0].numpy() - gt)[ok].mean())
            native, t = [], [time.perf_counter()]
            d1 = model.forward(l, r, native)[-1][0]
            t.append(time.perf_counter())
            l2, r2 = up2(l), up2(r)
            full = down2(model.forward(l2, r2)[-1][0])
            t.append(time.perf_counter())
            seeded = down2(model.forward_last_seeded(l2, r2, *native[-1]))
            t.append(time.perf_counter())
            rows.append(
                {
                    "pair": os.path.basename(p),
                    "epe_1x": epe(d1),
                    "epe_2x_full": epe(full),
                    "epe_2x_seeded": epe(seeded),
                    "s_1x": t[1] - t[0],
                    "s_2x_full": t[2] - t[1],
                    "s_2x_seeded": t[3] - t[2],
                }
            )
    mean = {k: statistics.mean(r[k] for r in rows) for k in rows[0] if k != "pair"}
    print(json.dumps({"data": a.data, "pairs": rows, "mean": mean}))
    return 0


def cmd_flops(a):
    model, _ = load_model(a.model)
    model.eval()
    l, r = (torch.from_numpy(x) for x in sample_pair(a.size))
    total = conv_flops(model, l, r)
    mpx = a.size * a.size / 1e6
    print(json.dumps({"size": a.size, "gflop": total / 1e9, "gflop_per_mpx": total / 1e9 / mpx}))
    return 0


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    for name, size in (("parity", 256), ("bench", 1024), ("flops", 512)):
        s = sub.add_parser(name)
        s.add_argument("--model", default="models/default")
        s.add_argument("--size", type=int, default=size)
        s.add_argument("--reps", type=int, default=3)
    t = sub.add_parser("train")
    t.add_argument("--model", default="models/default")
    t.add_argument("--crop", type=int, default=128)
    t.add_argument("--batch", type=int, default=4)
    t.add_argument("--iters", type=int, default=3)
    e = sub.add_parser("seeded")
    e.add_argument("--model", default="models/default")
    e.add_argument("--data", required=True)
    e.add_argument("--pairs", type=int, default=6)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    if not os.path.isfile(os.path.join(a.model, "core.safetensors")):
        print(f"torch_core: no core.safetensors in {a.model}", file=sys.stderr)
        return 2
    cmds = {"parity": cmd_parity, "bench": cmd_bench, "train": cmd_train, "flops": cmd_flops}
    return {**cmds, "seeded": cmd_seeded}[a.cmd](a)


if __name__ == "__main__":
    sys.exit(main())
