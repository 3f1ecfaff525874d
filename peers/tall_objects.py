#!/usr/bin/env python3
"""Benchmark-only diagnostic: how much of each small tall object's height a method recovers.

Not part of the Rust build or runtime. For every pair of a US3D-layout set with ground truth and
every prediction folder given (float32 `<pair>.tif` as `cbem-run eval --out-dir` writes them, or
`<pair>_LEFT_DSP.tif` as `peers/sgbm.py --save-dir D` writes under D/sgbm_filled), it finds the
objects standing more than H px over their local ground and reports, per object size, the median
share of the object's peak height above the ground that the prediction reaches (1 = the top is
found, 0 = the object is flattened into the ground).

The local ground and the height direction follow `cbem-run eval`'s "above the local ground"
figure (docs/DESIGN.md §2.3): the ground truth's opening over a 41 x 41 square, each image turned
so that its residual against the local median has its longer tail upwards. Holes in a
prediction (-999, non-finite) are filled from the nearest answer in the row, as sgbm.py does.

    .peers-venv/bin/python peers/tall_objects.py --data DIR PRED [PRED ...] [--above 8]
"""
import argparse
import glob
import os

import cv2
import numpy as np
import tifffile

INVALID = -999.0
WINDOW = 41
STEP = 4


def fill_rows(d):
    d = d.copy()
    bad = ~np.isfinite(d) | (d == INVALID)
    xs = np.arange(d.shape[1])
    for y in range(d.shape[0]):
        b = bad[y]
        if b.all() or not b.any():
            continue
        idx = np.where(~b)[0]
        i = np.clip(np.searchsorted(idx, xs), 0, len(idx) - 1)
        j = np.clip(i - 1, 0, len(idx) - 1)
        pick = np.where(np.abs(idx[i] - xs) < np.abs(idx[j] - xs), idx[i], idx[j])
        d[y, b] = d[y, pick[b]]
    return d


def height_sign(gt, valid):
    sub = np.where(valid, gt, np.nan)[::STEP, ::STEP]
    r = WINDOW // STEP // 2
    pad = np.pad(sub, r, constant_values=np.nan)
    win = np.lib.stride_tricks.sliding_window_view(pad, (2 * r + 1, 2 * r + 1))
    med = np.nanmedian(win.reshape(*sub.shape, -1), axis=2)
    res = (sub - med)[np.isfinite(sub)]
    if res.size == 0:
        return 1.0
    return 1.0 if np.percentile(res, 99) >= np.percentile(-res, 99) else -1.0


def opening(g, valid):
    k = np.ones((WINDOW, WINDOW), np.uint8)
    e = cv2.erode(np.where(valid, g, np.inf).astype(np.float32), k, borderType=cv2.BORDER_REPLICATE)
    e = np.where(np.isfinite(e), e, -np.inf).astype(np.float32)
    return cv2.dilate(e, k, borderType=cv2.BORDER_REPLICATE)


def prediction(folder, name):
    for f in (f"{name}.tif", f"{name}_LEFT_DSP.tif"):
        p = os.path.join(folder, f)
        if os.path.isfile(p):
            return p
    raise SystemExit(f"error: {folder}: no prediction for pair {name}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--above", type=float, default=8.0, help="object threshold, px over the ground")
    ap.add_argument("--dmax", type=float, default=64.0)
    ap.add_argument("pred", nargs="+")
    a = ap.parse_args()
    gts = sorted(glob.glob(os.path.join(a.data, "*_LEFT_DSP.tif")))
    if not gts:
        raise SystemExit(f"error: {a.data}: no *_LEFT_DSP.tif")
    for folder in a.pred:
        sizes = {"< 60 px": [], "60-300 px": [], ">= 300 px": []}
        for gp in gts:
            name = os.path.basename(gp)[: -len("_LEFT_DSP.tif")]
            gt = tifffile.imread(gp).astype(np.float32)
            d = fill_rows(tifffile.imread(prediction(folder, name)).astype(np.float32))
            valid = np.isfinite(gt) & (gt != INVALID) & (gt >= -a.dmax) & (gt < a.dmax)
            s = height_sign(gt, valid)
            g, d = s * gt, s * d
            ground = opening(g, valid)
            obj = valid & (g - ground > a.above)
            n, lab, st, _ = cv2.connectedComponentsWithStats(obj.astype(np.uint8), connectivity=8)
            for i in range(1, n):
                m = lab == i
                peak = (g[m] - ground[m]).max()
                got = (d[m] - ground[m]).max()
                key = "< 60 px" if st[i, 4] < 60 else ("60-300 px" if st[i, 4] < 300 else ">= 300 px")
                sizes[key].append(got / peak)
        parts = [f"{k} ({len(v)}) {np.median(v):.2f}" for k, v in sizes.items() if v]
        print(f"{folder}: peak recovered, median by object area: " + ", ".join(parts))


if __name__ == "__main__":
    main()
