#!/usr/bin/env python3
"""Benchmark-only peer: OpenCV StereoSGBM and StereoSGBM + WLS on US3D-layout pairs.

Reports EPE, D1 (>3 px), bad1 (>1 px), density and seconds per pair, so the project's learned model
can be compared with a classical baseline. It is NOT part of the Rust build or runtime; nothing in
the project imports or calls it.

    scripts/setup-peers.sh
    .peers-venv/bin/python peers/sgbm.py --data DIR [--dmax 64] [--json OUT.json] [--save-dir D] [--pad]

DIR holds *_LEFT_RGB.tif, *_RIGHT_RGB.tif and *_LEFT_DSP.tif (float32, -999 invalid), e.g. from
`target/release/cbem synth`. Conventions follow the project (README "Conventions"): left pixel
(x, y) matches right pixel (x - d, y), which is also OpenCV's; a pixel counts only where the GT is
finite, != -999 and inside the searched range [-dmax, dmax); metrics are pooled over those pixels.

Methods:
  sgbm      SGBM's own output. SGBM leaves holes (uniqueness / left-right / speckle rejections and
            the image borders it cannot search). "filled" metrics cover every valid-GT pixel, holes
            filled per row with the nearest matched pixel's disparity (left or right, whichever is
            closer); "matched" metrics cover only the pixels SGBM matched; density = matched share.
  sgbm_wls  ximgproc DisparityWLSFilter (lambda 8000, sigma 1.5) with a right matcher; its output
            is dense, any pixel it still leaves invalid is filled the same way and counted.
SGBM cannot search the dmax columns at each side of the image and leaves them unmatched; --pad
replicate-pads the images by dmax columns so those pixels are matched too (fairer on small tiles).
--save-dir D writes D/sgbm/<name>_LEFT_DSP.tif and D/sgbm_wls/<name>_LEFT_DSP.tif (float32, -999
where unmatched, before hole filling) and the filled maps under D/sgbm_filled/ and D/sgbm_wls_filled/,
which `target/release/cbem baseline --data DIR --pred D/sgbm_filled --dmax 64` scores with the
runner's own metrics (small tall objects included).
"""
import argparse
import glob
import json
import os
import sys
import time

import cv2
import numpy as np
import tifffile

cv2.setNumThreads(1)
INVALID = -999.0


def grey8(path):
    """Mean of the first three bands (or the single band) / full scale, as Raster::intensity,
    then to 8 bit for OpenCV."""
    a = tifffile.imread(path)
    if a.ndim == 3 and a.shape[0] <= 4 and a.shape[-1] > 4:  # planar (bands, h, w)
        a = np.moveaxis(a, 0, -1)
    scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(a.dtype, 1.0)
    a = a.astype(np.float64)
    v = (a[..., :3].mean(axis=-1) if a.ndim == 3 else a) / scale
    if not np.isfinite(v).all():
        sys.exit(f"{path}: {np.count_nonzero(~np.isfinite(v))} non-finite pixels")
    if scale == 1.0 and v.max() < 0.25:
        # a float view of dim content (an 11-bit band in 16 bits, as `cbem render` writes the
        # GaoFen-7 pairs) would quantise to a few grey levels: stretch its 0.5-99.5 percentiles
        # to the 8-bit range, as an SGBM user would
        lo, hi = np.percentile(v, [0.5, 99.5])
        v = (v - lo) / max(hi - lo, 1e-9)
    return np.clip(np.rint(v * 255.0), 0, 255).astype(np.uint8)


def make_sgbm(dmax):
    bs = 5  # small window: keeps building edges sharp on 256-1024 px tiles; SGM's path costs
    #         (P1, P2) supply the regularisation a large window would. OpenCV suggests 3..11.
    cn = 1  # grey input
    return cv2.StereoSGBM_create(
        minDisparity=-dmax,
        numDisparities=2 * dmax,  # searched range [-dmax, dmax - 1]; multiple of 16
        blockSize=bs,
        P1=8 * cn * bs * bs,
        P2=32 * cn * bs * bs,
        disp12MaxDiff=1,
        preFilterCap=63,
        uniquenessRatio=10,  # OpenCV docs: 5..15 is usually good enough
        speckleWindowSize=100,  # docs: 50..200
        speckleRange=2,  # docs: 1 or 2 (times 16 internally)
        # 3WAY: the mode the ximgproc WLS tutorial uses; 3 paths per pass, about twice as fast as
        # the default 5-path SGBM and far cheaper than HH (8 paths, full-size cost buffer) at a
        # small accuracy cost, which matters on 1 thread.
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )


def to_float(raw, min_disp):
    """OpenCV int16 fixed point (x16) -> float32 px, -999 where unmatched ((min_disp-1)*16 or less)."""
    d = raw.astype(np.float32) / 16.0
    d[raw < min_disp * 16] = INVALID
    return d


def fill_rows(d):
    """Each invalid pixel takes the disparity of the nearest matched pixel on its row (ties: left).
    Rows with no match at all get the image's median matched disparity (0 if none)."""
    out = d.copy()
    ok = d != INVALID
    med = float(np.median(d[ok])) if ok.any() else 0.0
    x = np.arange(d.shape[1])
    for y in range(d.shape[0]):
        v = ok[y]
        if not v.any():
            out[y] = med
            continue
        if v.all():
            continue
        xs = x[v]
        i = np.clip(np.searchsorted(xs, x), 1, len(xs) - 1) if len(xs) > 1 else np.zeros_like(x)
        lft, rgt = xs[np.maximum(i - 1, 0)], xs[i]
        near = np.where(np.abs(x - lft) <= np.abs(rgt - x), lft, rgt)
        out[y, ~v] = d[y, near[~v]]
    return out


class Acc:
    """Pooled sums of |err|, >3 px and >1 px counts, plus per-image EPE for the image mean."""

    def __init__(self):
        self.n = self.abs = self.d1 = self.b1 = 0.0
        self.per_image = []

    def add(self, err):
        if err.size:
            self.n += err.size
            self.abs += float(err.sum())
            self.d1 += float((err > 3).sum())
            self.b1 += float((err > 1).sum())
            self.per_image.append(float(err.mean()))

    def result(self):
        n = max(self.n, 1)
        return {"epe": self.abs / n, "d1_pct": 100 * self.d1 / n, "bad1_pct": 100 * self.b1 / n,
                "epe_image_mean": float(np.mean(self.per_image)) if self.per_image else None,
                "pixels": int(self.n)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--dmax", type=int, default=64)
    ap.add_argument("--json")
    ap.add_argument("--save-dir")
    ap.add_argument("--pad", action="store_true",
                    help="replicate-pad both images by dmax columns left and right before matching "
                         "and crop after; without it SGBM leaves dmax border columns on each side "
                         "unmatched (it cannot search there), which dominates small tiles")
    args = ap.parse_args()
    dmax = -(-args.dmax // 8) * 8  # 2*dmax must be a multiple of 16
    if dmax != args.dmax:
        print(f"dmax rounded up to {dmax} (2*dmax must be a multiple of 16)", file=sys.stderr)

    lefts = sorted(glob.glob(os.path.join(args.data, "*_LEFT_RGB.tif")))
    if not lefts:
        sys.exit(f"no *_LEFT_RGB.tif in {args.data}")
    methods = ("sgbm", "sgbm_wls")
    acc = {m: {"filled": Acc(), "matched": Acc(), "negated": Acc(), "highest": Acc()}
           for m in methods}
    valid_total = {m: 0 for m in methods}
    matched_total = {m: 0 for m in methods}
    secs = {m: 0.0 for m in methods}
    pairs = 0
    for lp in lefts:
        stem = lp[: -len("_LEFT_RGB.tif")]
        rp, gp = stem + "_RIGHT_RGB.tif", stem + "_LEFT_DSP.tif"
        if not (os.path.exists(rp) and os.path.exists(gp)):
            print(f"skip {lp}: missing right image or GT", file=sys.stderr)
            continue
        L, R = grey8(lp), grey8(rp)
        p = dmax if args.pad else 0
        if p:
            L, R = (cv2.copyMakeBorder(im, 0, 0, p, p, cv2.BORDER_REPLICATE) for im in (L, R))
        gt = tifffile.imread(gp).astype(np.float32)
        gv = np.isfinite(gt) & (gt != INVALID) & (gt >= -dmax) & (gt < dmax)

        left = make_sgbm(dmax)
        t0 = time.perf_counter()
        raw_l = left.compute(L, R)
        t1 = time.perf_counter()
        right = cv2.ximgproc.createRightMatcher(left)
        raw_r = right.compute(R, L)
        wls = cv2.ximgproc.createDisparityWLSFilter(left)
        wls.setLambda(8000.0)
        wls.setSigmaColor(1.5)
        raw_w = wls.filter(raw_l, L, disparity_map_right=raw_r)
        t2 = time.perf_counter()
        secs["sgbm"] += t1 - t0
        secs["sgbm_wls"] += t2 - t0  # includes the left SGBM pass it filters

        for m, raw in (("sgbm", raw_l), ("sgbm_wls", raw_w)):
            d = to_float(raw[:, p : raw.shape[1] - p], -dmax)
            t = time.perf_counter()
            f = fill_rows(d)
            secs[m] += time.perf_counter() - t
            hit = gv & (d != INVALID)
            valid_total[m] += int(gv.sum())
            matched_total[m] += int(hit.sum())
            acc[m]["filled"].add(np.abs(f[gv] - gt[gv]))
            acc[m]["matched"].add(np.abs(d[hit] - gt[hit]))
            acc[m]["negated"].add(np.abs(-f[gv] - gt[gv]))  # sign sanity check
            # the image's highest 5 % of valid ground truth, as cbem-run eval's "highest 5 %"
            if gv.any():
                top = gv & (gt >= np.sort(gt[gv])[int(gv.sum() * 0.95)])
                acc[m]["highest"].add(np.abs(f[top] - gt[top]))
            if args.save_dir:
                od = os.path.join(args.save_dir, m)
                os.makedirs(od, exist_ok=True)
                tifffile.imwrite(os.path.join(od, os.path.basename(gp)), d.astype(np.float32))
                # and hole-filled, as the "filled" metrics see it (`cbem baseline --pred` reads it)
                os.makedirs(od + "_filled", exist_ok=True)
                tifffile.imwrite(os.path.join(od + "_filled", os.path.basename(gp)), f.astype(np.float32))
        pairs += 1

    res = {"pairs": pairs, "dmax": dmax, "pad": bool(args.pad), "data": os.path.abspath(args.data),
           "opencv": cv2.__version__}
    for m in methods:
        res[m] = {
            "filled": acc[m]["filled"].result(),
            "matched": acc[m]["matched"].result(),
            "density": matched_total[m] / max(valid_total[m], 1),
            "sec_per_pair": secs[m] / max(pairs, 1),
            "epe_negated": acc[m]["negated"].result()["epe"],
            "highest5": acc[m]["highest"].result(),
        }

    print(f"{pairs} pairs, dmax {dmax} (search [-{dmax}, {dmax})), pad {'on' if args.pad else 'off'}, "
          f"OpenCV {cv2.__version__}, 1 thread")
    print(f"{'method':<10} {'over':<8} {'EPE':>7} {'D1 %':>7} {'bad1 %':>7} {'density':>8} {'s/pair':>7}")
    for m in methods:
        r = res[m]
        for kind in ("filled", "matched"):
            k = r[kind]
            print(f"{m:<10} {kind:<8} {k['epe']:7.3f} {k['d1_pct']:7.2f} {k['bad1_pct']:7.2f} "
                  f"{r['density']:8.3f} {r['sec_per_pair']:7.3f}")
    print("highest 5 % of each image (filled): "
          + ", ".join(f"{m} EPE {res[m]['highest5']['epe']:.3f}" for m in methods))
    print("sign check (filled EPE vs EPE of the negated output): "
          + ", ".join(f"{m} {res[m]['filled']['epe']:.3f} vs {res[m]['epe_negated']:.3f}" for m in methods))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)


if __name__ == "__main__":
    main()
