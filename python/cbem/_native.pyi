"""Type stubs of the Rust extension `cbem._native` (python/src/lib.rs)."""

from os import PathLike
from typing import Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt

_Path = Union[str, "PathLike[str]"]
_Scales = Union[None, str, int, Sequence[int]]
_Facts = Tuple[int, int, float, float, float, float, int]

CONTRACT: dict
VERSION: str

def default_model_dir() -> str: ...
def scan_scene(left: _Path, right: _Path) -> _Facts: ...

class NativeModel:
    def __init__(self, path: _Path, ort_lib: _Path, threads: int) -> None: ...
    @property
    def path(self) -> str: ...
    @property
    def threads(self) -> int: ...
    @property
    def disparity_range(self) -> Tuple[float, float]: ...
    @property
    def has_cbem(self) -> bool: ...
    @property
    def ort_library(self) -> str: ...
    def match_arrays(
        self,
        left: npt.NDArray[np.generic],
        right: npt.NDArray[np.generic],
        min_disp: Optional[float] = None,
        max_disp: Optional[float] = None,
        scales: _Scales = None,
        wmf_radius: Optional[int] = None,
        nodata: Optional[float] = None,
        tile: Optional[int] = None,
        margin: Optional[int] = None,
        lr_fill: bool = False,
        upscaled_pass: Optional[str] = None,
    ) -> Tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]: ...
    def match_tile(
        self,
        left: _Path,
        right: _Path,
        facts: _Facts,
        cols: Tuple[int, int],
        rows: Tuple[int, int],
        tile: int,
        min_disp: Optional[float] = None,
        max_disp: Optional[float] = None,
        scales: _Scales = None,
        wmf_radius: Optional[int] = None,
        margin: Optional[int] = None,
        lr_fill: bool = False,
        upscaled_pass: Optional[str] = None,
    ) -> Tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]: ...
    def match_files(
        self,
        left: _Path,
        right: _Path,
        out: _Path,
        score: Optional[_Path] = None,
        preview: Optional[_Path] = None,
        right_out: Optional[_Path] = None,
        lr_mask: Optional[_Path] = None,
        min_disp: Optional[float] = None,
        max_disp: Optional[float] = None,
        scales: _Scales = None,
        wmf_radius: Optional[int] = None,
        tile: Optional[int] = None,
        margin: Optional[int] = None,
        lr_fill: bool = False,
        upscaled_pass: Optional[str] = None,
    ) -> str: ...

class TileSink:
    def __init__(self, path: _Path, like: _Path, width: int, height: int, tile: int) -> None: ...
    def put(self, x0: int, y0: int, data: npt.NDArray[np.float32]) -> None: ...
    def finish(self) -> None: ...
    def abort(self) -> None: ...
