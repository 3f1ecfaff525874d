"""A scene of any size on a Dask cluster: ``cbem.dask.match_scene``.

The scene becomes a Dask graph: one task scans both views for their whole-scene statistics
(the same pass ``cbem-run`` makes first), and one task per tile of ``tile`` px reads its own
window of both views (the interior plus the context margin, the right window widened by the
disparity search, exactly as the runner reads it) and runs the runner's tile code on it with
those statistics. The client writes each finished tile into one tiled GeoTIFF as it arrives,
so memory on the client is a few tiles. Each worker process loads the model once.

Every worker needs: this package installed (``pip install ./python``, which brings the pinned
``onnxruntime`` wheel), the model folder and both views at the same paths as the client (a
shared file system), and one core per task (``threads_per_worker=1``; the model's own
``threads`` sets the onnxruntime threads of a task).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

from . import Model, _native, _no_nodata, default_model_path

__all__ = ["match_scene"]

#: Models loaded in this (worker) process, by (folder, threads): one load per worker.
_MODELS: Dict[Tuple[str, int], Model] = {}


def _model(path: str, threads: int) -> Model:
    key = (path, threads)
    m = _MODELS.get(key)
    if m is None:
        m = _MODELS[key] = Model(path, threads)
    return m


def _scan(left: str, right: str) -> tuple:
    return _native.scan_scene(left, right)


def _tile(model: str, threads: int, left: str, right: str, facts: tuple, cols, rows, tile, options):
    d, s = _model(model, threads)._native.match_tile(
        left, right, facts, cols, rows, tile, **options
    )
    return cols, rows, d, s


def match_scene(
    left: "os.PathLike[str] | str",
    right: "os.PathLike[str] | str",
    out: "os.PathLike[str] | str",
    *,
    score: "Optional[os.PathLike[str] | str]" = None,
    client: Any = None,
    tile: int = 1024,
    model: "Optional[os.PathLike[str] | str]" = None,
    threads: int = 1,
    **options: Any,
) -> dict:
    """Matches the pair ``left``/``right`` (GeoTIFF or PNG paths) tile by tile on ``client`` (a
    ``distributed.Client``; None starts a ``LocalCluster`` with one single-threaded worker per
    core for this call) and writes the disparity (and ``score``) as tiled float32 GeoTIFFs
    with the left view's georeferencing and GDAL_NODATA -999, atomically.

    ``tile``: interior tile side (the unit of work; ``cbem-run infer --tile`` with the same
    value and options writes the same numbers). ``threads``: onnxruntime threads per task.
    ``options``: those of :meth:`cbem.Model.match_files` (``min_disp``, ``max_disp``,
    ``scales``, ``wmf_radius``, ``margin``, ``lr_fill``, ``upscaled_pass``).

    Returns a report: scene size, tiles, workers, wall seconds and seconds per Mpx.
    """
    import dask
    from distributed import Client, LocalCluster, as_completed

    _no_nodata(options)
    if "tile" in options:
        raise TypeError("give tile as match_scene's own argument")
    if int(tile) <= 0:
        from ._errors import InputError

        raise InputError(f"tile must be a positive number of pixels, got {tile}")
    paths = [os.path.abspath(os.fspath(p)) for p in (left, right)]
    folder = os.path.abspath(os.fspath(model)) if model is not None else str(default_model_path())
    t0 = time.perf_counter()
    own = None
    if client is None:
        cluster = LocalCluster(threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
        own = (client, cluster)
    try:
        # the scan runs first on the cluster: the grid needs the size, and every tile the
        # whole-scene statistics (a small tuple, passed to the tiles by value)
        facts = client.compute(dask.delayed(_scan, pure=True)(*paths)).result()
        w, h = facts[0], facts[1]
        tiles = [
            ((x0, min(x0 + tile, w)), (y0, min(y0 + tile, h)))
            for y0 in range(0, h, tile)
            for x0 in range(0, w, tile)
        ]
        blocks = [
            dask.delayed(_tile, pure=True)(
                folder, threads, paths[0], paths[1], facts, cols, rows, tile, options
            )
            for cols, rows in tiles
        ]
        sinks = [_native.TileSink(os.fspath(out), paths[0], w, h, tile)]
        if score is not None:
            sinks.append(_native.TileSink(os.fspath(score), paths[0], w, h, tile))
        try:
            futures = client.compute(blocks)
            for fut, (cols, rows, d, s) in as_completed(futures, with_results=True):
                sinks[0].put(cols[0], rows[0], d)
                if len(sinks) > 1:
                    sinks[1].put(cols[0], rows[0], s)
                fut.release()
            for s in sinks:
                s.finish()
        except BaseException:
            for s in sinks:
                s.abort()
            raise
        workers = len(client.scheduler_info().get("workers", {}))
    finally:
        if own is not None:
            own[0].close()
            own[1].close()
    secs = time.perf_counter() - t0
    return {
        "width": w,
        "height": h,
        "tile": tile,
        "tiles": len(tiles),
        "workers": workers,
        "seconds": secs,
        "s_per_mpx": secs / (w * h / 1e6),
        "out": os.fspath(out),
        "score": None if score is None else os.fspath(score),
        "model": folder,
    }
