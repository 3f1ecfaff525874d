"""cbem.dask.match_scene on a LocalCluster against cbem-run on the same 2048 x 2048 scene."""

from __future__ import annotations

import subprocess
import time

import numpy as np
import pytest

import cbem
import cbem.dask
from conftest import read, run_infer

distributed = pytest.importorskip("distributed")

#: The scene side the issue asks for; the synthetic generator makes it in a few seconds.
SIDE = 2048


@pytest.fixture(scope="module")
def scene(cbem_bin, tmp_path_factory):
    """A 2048 x 2048 synthetic city pair (unseen domain city-c), made by `cbem synth`."""
    d = tmp_path_factory.mktemp("scene")
    subprocess.run(
        [str(cbem_bin), "synth", "--out", str(d), "--pairs", "1", "--size", str(SIDE),
         "--seed", "77", "--domain", "city-c"],
        check=True, capture_output=True,
    )
    return d / "SYN_77_000_LEFT_RGB.tif", d / "SYN_77_000_RIGHT_RGB.tif"


@pytest.fixture(scope="module")
def client():
    cluster = distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    )
    c = distributed.Client(cluster)
    yield c
    c.close()
    cluster.close()


def test_match_scene_equals_cbem_run(scene, client, cbem_run, tmp_path, capsys):
    left, right = scene
    # One scale keeps a 1024 px tile's graph at ~3 GiB per worker and the test at a few minutes;
    # the tile code is the same for every option.
    t = time.perf_counter()
    want = run_infer(cbem_run, left, right, tmp_path, "--tile", "1024", "--scales", "1")
    run_secs = time.perf_counter() - t
    rep = cbem.dask.match_scene(
        left, right, tmp_path / "dd.tif", score=tmp_path / "ds.tif", client=client,
        tile=1024, threads=1, scales=1,
    )
    assert (rep["width"], rep["height"], rep["tiles"], rep["workers"]) == (SIDE, SIDE, 4, 2)
    # the same tile code on the same windows with the same whole-scene statistics: equal
    np.testing.assert_array_equal(read(tmp_path / "dd.tif"), read(tmp_path / "d.tif"))
    np.testing.assert_array_equal(read(tmp_path / "ds.tif"), read(tmp_path / "s.tif"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.tif", "dd.tif", "ds.tif", "s.tif"]
    with capsys.disabled():
        print(
            f"\n[dask 2048x2048, --scales 1, tile 1024] cbem-run (2 threads): {run_secs:.1f} s "
            f"({want['s_per_mpx']:.2f} s/Mpx of inference); match_scene (2 workers x 1 thread): "
            f"{rep['seconds']:.1f} s ({rep['s_per_mpx']:.2f} s/Mpx wall)"
        )


def test_match_scene_errors_leave_nothing(pair, client, tmp_path):
    with pytest.raises(cbem.FileError):
        cbem.dask.match_scene(tmp_path / "missing.tif", pair[1], tmp_path / "d.tif", client=client)
    with pytest.raises(cbem.InputError, match="tile"):
        cbem.dask.match_scene(pair[0], pair[1], tmp_path / "d.tif", client=client, tile=0)
    assert list(tmp_path.iterdir()) == []


def test_match_scene_small_tiles_equal_cbem_run(pair, client, cbem_run, tmp_path):
    """Edge tiles, a shifted range and the default two-scale fusion on a 256 px pair."""
    left, right = pair
    run_infer(cbem_run, left, right, tmp_path, "--tile", "96", "--min-disp", "-30",
              "--max-disp", "40")
    cbem.dask.match_scene(left, right, tmp_path / "dd.tif", client=client, tile=96,
                          min_disp=-30, max_disp=40)
    np.testing.assert_array_equal(read(tmp_path / "dd.tif"), read(tmp_path / "d.tif"))
