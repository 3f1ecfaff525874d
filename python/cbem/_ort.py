"""Finding the libonnxruntime that the pinned PyPI ``onnxruntime`` wheel bundles.

cbem's extension loads that very file at run time (docs/DESIGN.md §10): no second copy of the
library ships with cbem and nothing is downloaded. The ``onnxruntime`` Python module itself is
never imported, so its own (statically linked) copy is not loaded into the process either.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

from ._errors import FileError

#: The onnxruntime release the runner's bindings are built against.
ORT_VERSION = "1.31.1"


def library_path() -> Path:
    """The bundled ``libonnxruntime`` of the installed ``onnxruntime`` wheel.

    ``ORT_DYLIB_PATH``, the variable the runner honours too, overrides the lookup.
    """
    env = os.environ.get("ORT_DYLIB_PATH")
    if env:
        p = Path(env)
        if not p.is_file():
            raise FileError(f"ORT_DYLIB_PATH names {p}, which does not exist")
        return p
    spec = importlib.util.find_spec("onnxruntime")
    if spec is None or not spec.submodule_search_locations:
        raise FileError(
            f"the onnxruntime package is not installed; pip install onnxruntime=={ORT_VERSION}"
        )
    for base in spec.submodule_search_locations:
        capi = Path(base) / "capi"
        exact = sorted(capi.glob(f"libonnxruntime.so.{ORT_VERSION}"))
        found = exact or sorted(capi.glob("libonnxruntime.so*")) or sorted(
            capi.glob("onnxruntime.dll")
        ) or sorted(capi.glob("libonnxruntime*.dylib"))
        if found:
            return found[0]
    raise FileError(
        f"no libonnxruntime in the onnxruntime package at {list(spec.submodule_search_locations)}; "
        f"pip install onnxruntime=={ORT_VERSION}"
    )
