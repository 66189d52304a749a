"""The Khronos glTF-Validator, pinned in tools/gltf-validator, for the tests of every GLB.

``npm ci`` in ``.ci/run`` installs it, and it runs under the machine's Node.js through
tools/gltf-validator/validate.mjs. In CI (``CI=true``) a missing validator fails the test
that wants it; elsewhere that test skips with the command to install it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOOL = ROOT / "tools" / "gltf-validator"


def _validator() -> list[str]:
    node = shutil.which("node")
    installed = (TOOL / "node_modules" / "gltf-validator" / "package.json").exists()
    if node and installed:
        return [node, str(TOOL / "validate.mjs")]
    why = ("no 'node' on PATH" if not node else "gltf-validator is not installed") + (
        f" (install with: npm ci --prefix {TOOL.relative_to(ROOT)})"
    )
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        pytest.fail(f"the glTF-Validator must run in CI: {why}")
    pytest.skip(why)


def validate(tmp_path: Path, data: bytes) -> dict:
    """The validator's JSON report on ``data``."""
    cmd = _validator()
    path = tmp_path / "scan.glb"
    path.write_bytes(data)
    proc = subprocess.run([*cmd, str(path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode in (0, 1), proc.stderr
    report = json.loads(proc.stdout)
    assert report["validatorVersion"] == "2.0.0-dev.3.10"  # the pinned version ran
    return report


def problems(report: dict) -> list[str]:
    return [
        f"{m['code']} at {m.get('pointer')}: {m['message']}"
        for m in report["issues"]["messages"]
        if m["severity"] <= 1
    ]
