"""cbem.Model and cbem.match_files against cbem-run on the same pixels."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

import cbem
from conftest import read, run_infer


@pytest.fixture(scope="module")
def model():
    return cbem.Model(threads=2)


@pytest.mark.parametrize(
    "flags,options",
    [
        ((), {}),
        (("--scales", "1", "--wmf-radius", "0"), {"scales": 1, "wmf_radius": 0}),
        (("--tile", "128", "--margin", "64", "--min-disp", "-40", "--max-disp", "24"),
         {"tile": 128, "margin": 64, "min_disp": -40, "max_disp": 24}),
        (("--upscaled-pass", "last"), {"upscaled_pass": "last"}),
        (("--scales", "1,1.75"), {"scales": [1, 1.75]}),
    ],
    ids=["default", "raw-single-scale", "tiled-shifted-range", "seeded-2x-pass", "fractional-scale"],
)
def test_match_equals_cbem_run(model, pair, cbem_run, tmp_path, flags, options):
    left, right = pair
    run_infer(cbem_run, left, right, tmp_path, *flags)
    d, s = model.match(read(left), read(right), **options)
    assert d.dtype == np.float32 and d.shape == (256, 256)
    # the same graphs, tiles and post-filter on the same intensities: bit for bit
    np.testing.assert_array_equal(d, read(tmp_path / "d.tif"))
    np.testing.assert_array_equal(s, read(tmp_path / "s.tif"))


def test_match_files_writes_what_cbem_run_writes(model, pair, cbem_run, tmp_path):
    left, right = pair
    want = run_infer(cbem_run, left, right, tmp_path)
    (tmp_path / "py").mkdir()
    rep = model.match_files(left, right, tmp_path / "py" / "d.tif", score=tmp_path / "py" / "s.tif",
                            preview=tmp_path / "py" / "p.png")
    assert rep["width"] == 256 and rep["tiles"] == want["tiles"]
    assert rep["disparity_min_max"] == want["disparity_min_max"]
    for name in ("d.tif", "s.tif"):
        np.testing.assert_array_equal(read(tmp_path / "py" / name), read(tmp_path / name))
    assert (tmp_path / "py" / "p.png").stat().st_size > 0
    assert sorted(p.name for p in (tmp_path / "py").iterdir()) == ["d.tif", "p.png", "s.tif"]


def test_module_match_files_and_dtypes(pair, tmp_path):
    left, right = pair
    rep = cbem.match_files(left, right, tmp_path / "d.tif", threads=1, scales=1, wmf_radius=0)
    assert rep["threads"] == 1 and rep["scales"] == [1]
    m = cbem.Model(threads=1)
    l8, r8 = read(left), read(right)
    d8, _ = m.match(l8, r8, scales=1, wmf_radius=0)
    # float32 already in [0, 1] and grey H x W inputs are taken as the runner takes them
    lf, rf = (l8.mean(axis=2) / 255).astype(np.float32), (r8.mean(axis=2) / 255).astype(np.float32)
    df, _ = m.match(lf, rf, scales=1, wmf_radius=0)
    # mean of 3 bands then / 255 in float64 here vs sum * 1/(3*255) in f32 there: last-bit input
    # differences, so a float tolerance, not equality
    assert np.abs(df - d8).max() < 1e-2
    d16, _ = m.match((l8.astype(np.uint16) * 257), (r8.astype(np.uint16) * 257), scales=1, wmf_radius=0)
    assert np.abs(d16 - d8).max() < 1e-2


def test_nodata_pixels_come_out_invalid(model, pair):
    left, right = pair
    l, r = read(left).copy(), read(right)
    l[100:140, 60:120] = 0
    d, s = model.match(l, r, nodata=0)
    hole = np.zeros(d.shape, bool)
    hole[100:140, 60:120] = True
    assert (d[hole] == cbem.INVALID).all() and (s[hole] == cbem.INVALID).all()
    assert np.isfinite(d[~hole]).all() and (d[~hole] != cbem.INVALID).mean() > 0.99
    # an alpha band flags the same pixels
    alpha = np.full(l.shape[:2] + (1,), 255, np.uint8)
    alpha[hole] = 0
    la = np.concatenate([read(left), alpha], axis=2)
    ra = np.concatenate([r, np.full_like(alpha, 255)], axis=2)
    da, _ = model.match(la, ra)
    assert (da[hole] == cbem.INVALID).all() and (da[~hole] != cbem.INVALID).mean() > 0.99


@pytest.mark.parametrize(
    "make,phrase",
    [
        (lambda l, r: (l.astype(np.int64), r), "uint8, uint16 or float32"),
        (lambda l, r: (l[:, :, :2], r), "shape"),
        (lambda l, r: (l[:128], r), "size"),
        (lambda l, r: (l[:16, :16], r[:16, :16]), "16x16"),
    ],
    ids=["dtype", "bands", "sizes", "too-small"],
)
def test_bad_arrays_raise_input_error(model, pair, make, phrase):
    l, r = make(read(pair[0]), read(pair[1]))
    with pytest.raises(cbem.InputError, match=phrase) as e:
        model.match(l, r)
    assert isinstance(e.value, ValueError) and isinstance(e.value, cbem.Error)
    assert "\n" not in str(e.value)


def test_bad_options_raise_input_error(model, pair):
    l, r = read(pair[0]), read(pair[1])
    with pytest.raises(cbem.InputError, match="min_disp must be below max_disp"):
        model.match(l, r, min_disp=10, max_disp=-10)
    with pytest.raises(cbem.InputError, match="scale"):
        model.match(l, r, scales=7)
    with pytest.raises(cbem.InputError, match="wmf_radius"):
        model.match(l, r, wmf_radius=10_000)
    with pytest.raises(cbem.InputError, match="upscaled_pass"):
        model.match(l, r, upscaled_pass="half")


def test_missing_files_raise_file_error(pair, tmp_path):
    with pytest.raises(cbem.FileError) as e:
        cbem.Model(tmp_path / "no-such-model")
    assert isinstance(e.value, OSError)
    m = cbem.Model(threads=1)
    with pytest.raises(cbem.FileError):
        m.match_files(tmp_path / "missing.tif", pair[1], tmp_path / "d.tif")
    with pytest.raises(cbem.FileError, match="out"):
        m.match_files(pair[0], pair[1], tmp_path / "no-folder" / "d.tif")
    assert list(tmp_path.iterdir()) == []


def test_gil_is_released_while_matching(pair):
    """Two threads, each with its own model: their matches overlap in time, which they could
    not if a match held the GIL (the second thread could not even record its start)."""
    l, r = read(pair[0]), read(pair[1])
    models = [cbem.Model(threads=1) for _ in range(2)]
    spans = [None, None]
    go = threading.Barrier(2)

    def work(i):
        go.wait()
        t0 = time.perf_counter()
        for _ in range(3):
            models[i].match(l, r, scales=1)
        spans[i] = (t0, time.perf_counter())

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    # the main thread also keeps running Python while both matches run
    ticks = 0
    while any(t.is_alive() for t in threads):
        ticks += 1
        time.sleep(0.001)
    for t in threads:
        t.join()
    (a0, a1), (b0, b1) = spans
    overlap = min(a1, b1) - max(a0, b0)
    assert overlap > 0.5 * min(a1 - a0, b1 - b0), spans
    assert ticks > 10


def test_degenerate_pairs_and_too_many_threads_warn(model, pair):
    l, r = read(pair[0]), read(pair[1])
    with pytest.warns(UserWarning, match="left view is constant"):
        d, _ = model.match(np.full_like(l, 90), r, scales=1)
    assert d.shape == (256, 256)
    with pytest.warns(UserWarning, match="identical statistics"):
        model.match(l, l.copy(), scales=1)
    with pytest.warns(UserWarning, match="capped"):
        m = cbem.Model(threads=10_000)
    assert m.threads == len(__import__("os").sched_getaffinity(0))
