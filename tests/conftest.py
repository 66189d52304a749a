"""Shared pytest fixtures."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = (
    Path(os.environ.get("TOOTHSEG_SHARED", ROOT.parent / "shared")) / "data" / "iosseg-train"
)


@pytest.fixture(scope="session")
def iosseg_dir() -> Path:
    """Folder of the 120 real labelled scans; skips when ../shared is absent."""
    if not (SHARED_DATA / "007_U.ply").exists():
        pytest.skip(
            f"real scans not available: {SHARED_DATA} is absent (needs ../shared beside "
            "the checkout)"
        )
    return SHARED_DATA


def real_scan_paths(names: list[str]) -> list[Path]:
    return [SHARED_DATA / f"{n}.ply" for n in names]
