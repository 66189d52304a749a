"""The tree stays ruff- and mypy-clean (the issue's bar), checked in CI."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _tool(name: str) -> str:
    exe = Path(sys.executable).with_name(name)
    if exe.exists():
        return str(exe)
    found = shutil.which(name)
    if not found:
        pytest.skip(f"{name} is not installed (it is in the 'dev' extra)")
    return found


def test_ruff_clean():
    proc = subprocess.run(
        [_tool("ruff"), "check", "--output-format", "concise", "."],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_ruff_formatted():
    proc = subprocess.run(
        [_tool("ruff"), "format", "--check", "."], cwd=ROOT, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_mypy_clean():
    proc = subprocess.run([_tool("mypy")], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_mypy_is_strict_on_the_library():
    """The library is checked with ``strict = true``: no override relaxes a ``toothseg.*``
    module, and no library's missing types are ignored globally."""
    import tomllib

    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["mypy"]
    assert cfg["strict"] is True
    assert "ignore_missing_imports" not in cfg
    assert "toothseg" in cfg["packages"]
    for override in cfg.get("overrides", []):
        modules = (
            override["module"] if isinstance(override["module"], list) else [override["module"]]
        )
        relaxed = {k for k, v in override.items() if k != "module" and v is False}
        library = [m for m in modules if m == "toothseg" or m.startswith("toothseg.")]
        assert not (library and relaxed), f"{library} relax {sorted(relaxed)}"
        if override.get("ignore_missing_imports"):
            assert not library, library
