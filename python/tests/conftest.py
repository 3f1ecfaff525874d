"""Shared fixtures: the repository's samples, the cbem-run binary the Rust build made, and a
runner for it. The tests compare the binding with cbem-run on the same files."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
import tifffile

ROOT = Path(__file__).resolve().parents[2]
SAMPLES = ROOT / "samples" / "city-c"


def _binary(name: str) -> Path:
    env = os.environ.get(f"CBEM_{name.upper().replace('-', '_')}")
    p = Path(env) if env else ROOT / "target" / "release" / name
    if not p.is_file():
        pytest.fail(f"{p} is missing: build it first (cargo build --release -p cbem-runner -p cbem)")
    return p


@pytest.fixture(scope="session")
def cbem_run() -> Path:
    return _binary("cbem-run")


@pytest.fixture(scope="session")
def cbem_bin() -> Path:
    return _binary("cbem")


@pytest.fixture(scope="session")
def pair():
    """The first city-c sample pair: (left path, right path)."""
    return SAMPLES / "SYN_3001_000_LEFT_RGB.tif", SAMPLES / "SYN_3001_000_RIGHT_RGB.tif"


def read(path) -> np.ndarray:
    return tifffile.imread(str(path))


def run_infer(cbem_run: Path, left, right, out_dir: Path, *flags: str, threads: int = 2) -> dict:
    """cbem-run infer with its disparity and score in out_dir; returns the JSON report."""
    out = subprocess.run(
        [
            str(cbem_run),
            "--json",
            "--threads",
            str(threads),
            "infer",
            "--left",
            str(left),
            "--right",
            str(right),
            "--out",
            str(out_dir / "d.tif"),
            "--score",
            str(out_dir / "s.tif"),
            *flags,
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)
