"""cbem-stereo in Python: the runner's stereo matching of epipolar-rectified satellite pairs.

A thin binding over the Rust runner (``cbem-run``): the same onnxruntime graphs, tiling,
post-filter and error score, so the numbers equal ``cbem-run infer`` on the same pixels.

>>> import cbem
>>> model = cbem.Model()                      # models/default, as cbem-run finds it
>>> disparity, score = model.match(left, right)   # numpy arrays in, float32 H x W out

Disparity is signed: the left pixel (x, y) matches the right pixel (x - d, y). Invalid pixels
(no data in the left view, or a non-finite network output) are ``cbem.INVALID`` (-999). The
score is CBEM's probability that the disparity is off by more than 1 px (the model's sigma in
pixels for a model without CBEM).

``cbem.dask.match_scene`` runs a scene of any size on a Dask cluster.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path
from typing import Any, Optional, Sequence, Tuple, Union

import numpy as np

from . import _native
from ._errors import Error, FileError, InputError
from ._ort import ORT_VERSION, library_path

__all__ = [
    "Model",
    "match_files",
    "default_model_path",
    "Error",
    "InputError",
    "FileError",
    "INVALID",
    "ORT_VERSION",
]

#: The value of invalid pixels in every disparity and score output (the graph contract's marker).
INVALID: float = float(_native.CONTRACT["invalid"])

PathLike = Union[str, "os.PathLike[str]"]
Scales = Union[None, str, float, Sequence[float]]


def default_model_path() -> Path:
    """The model folder used when none is named: ``$CBEM_MODEL`` if set, else the one
    ``cbem-run`` finds (``models/default``, else ``models/tiny``, of the checkout the package
    was built from)."""
    env = os.environ.get("CBEM_MODEL")
    if env:
        return Path(env)
    return Path(_native.default_model_dir())


def _default_threads() -> int:
    # the cores this process may run on, as cbem-run counts them
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class Model:
    """A model folder loaded once (onnxruntime sessions on its core and CBEM graphs).

    ``path``: a model folder with ``model.json`` (default: :func:`default_model_path`).
    ``threads``: onnxruntime intra-op threads (default: every core this process may use).

    One model runs one match at a time (calls from several threads queue); for parallel work
    use one model per thread or process. The GIL is released while a match runs.
    """

    def __init__(self, path: Optional[PathLike] = None, threads: Optional[int] = None):
        folder = Path(path) if path is not None else default_model_path()
        cores = _default_threads()
        n = cores if threads is None else int(threads)
        if n > cores:
            # more onnxruntime threads than cores only contend
            warnings.warn(f"threads={n} capped at the {cores} available core(s)", stacklevel=2)
            n = cores
        self._native = _native.NativeModel(str(folder), str(library_path()), n)

    @property
    def path(self) -> Path:
        """The model folder."""
        return Path(self._native.path)

    @property
    def threads(self) -> int:
        """onnxruntime intra-op threads."""
        return int(self._native.threads)

    @property
    def disparity_range(self) -> Tuple[float, float]:
        """The model's native search range [min, max) in pixels."""
        return tuple(self._native.disparity_range)  # type: ignore[return-value]

    @property
    def has_cbem(self) -> bool:
        """Whether the score is CBEM's error probability (else the model's sigma)."""
        return bool(self._native.has_cbem)

    def __repr__(self) -> str:
        if not hasattr(self, "_native"):  # a constructor that raised
            return "cbem.Model(<not loaded>)"
        return f"cbem.Model({str(self.path)!r}, threads={self.threads})"

    def match(
        self,
        left: np.ndarray,
        right: np.ndarray,
        *,
        min_disp: Optional[float] = None,
        max_disp: Optional[float] = None,
        scales: Scales = None,
        wmf_radius: Optional[int] = None,
        nodata: Optional[float] = None,
        tile: Optional[int] = None,
        margin: Optional[int] = None,
        lr_fill: bool = False,
        upscaled_pass: Optional[str] = None,
    ) -> Tuple[np.ndarray, np.ndarray]:
        """Disparity and error score of a rectified pair.

        ``left``, ``right``: arrays H x W or H x W x C (C = 1, 3 or 4; a 4th band is alpha),
        uint8, uint16 (divided by 255 / 65535, as a file of that type) or float32 (already in
        [0, 1]). Options are those of ``cbem-run infer`` (``None`` keeps its default):
        ``min_disp``/``max_disp`` the search range, ``scales`` (e.g. ``"auto"``, ``1``,
        ``[1, 2]`` or ``[1, 1.75]``: multiples of 0.25 from 1 to 4), ``wmf_radius`` (0 turns
        the post-filter off), ``tile`` and ``margin``, ``lr_fill``, ``upscaled_pass``
        (``"full"``, the default, or ``"last"``: the seeded last-stage upscaled pass). ``nodata``: a raw value that marks pixels without data when every band
        holds it (alpha 0 does too); they stay out of the statistics and come out
        :data:`INVALID`.

        Returns ``(disparity, score)``, float32 H x W. Raises :class:`InputError` for bad input.
        """
        return self._native.match_arrays(
            left,
            right,
            min_disp=min_disp,
            max_disp=max_disp,
            scales=scales,
            wmf_radius=wmf_radius,
            nodata=nodata,
            tile=tile,
            margin=margin,
            lr_fill=lr_fill,
            upscaled_pass=upscaled_pass,
        )

    def match_files(
        self,
        left: PathLike,
        right: PathLike,
        out: PathLike,
        *,
        score: Optional[PathLike] = None,
        preview: Optional[PathLike] = None,
        right_out: Optional[PathLike] = None,
        lr_mask: Optional[PathLike] = None,
        **options: Any,
    ) -> dict:
        """``cbem-run infer`` with this model: the same outputs (tiled GeoTIFF with the
        input's georeferencing and GDAL_NODATA -999, PNG preview), written atomically.
        ``options`` as for :meth:`match` (without ``nodata``: a file's own GDAL_NODATA tag
        and alpha band are honoured). Returns the run's report as a dict.
        """
        _no_nodata(options)
        text = self._native.match_files(
            _s(left),
            _s(right),
            _s(out),
            score=_opt(score),
            preview=_opt(preview),
            right_out=_opt(right_out),
            lr_mask=_opt(lr_mask),
            **options,
        )
        return json.loads(text)


def _s(p: PathLike) -> str:
    return os.fspath(p)


def _opt(p: Optional[PathLike]) -> Optional[str]:
    return None if p is None else os.fspath(p)


def _no_nodata(options: dict) -> None:
    if "nodata" in options:
        raise InputError(
            "nodata: files carry their own no-data value (GDAL_NODATA) and alpha band"
        )


def match_files(
    left: PathLike,
    right: PathLike,
    out: PathLike,
    *,
    score: Optional[PathLike] = None,
    preview: Optional[PathLike] = None,
    model: Optional[PathLike] = None,
    threads: Optional[int] = None,
    **options: Any,
) -> dict:
    """``cbem-run infer`` from Python: loads ``model`` (default :func:`default_model_path`) and
    runs :meth:`Model.match_files`. Returns the report as a dict."""
    return Model(model, threads).match_files(
        left, right, out, score=score, preview=preview, **options
    )
