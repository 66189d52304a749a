"""Layering: the library never imports the web or queue layers."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = ("service", "worker", "fastapi", "celery", "redis", "uvicorn", "starlette")
# the launcher is the one sanctioned crossing, and imports lazily inside a function
ALLOWED_FILES = {"serve.py"}


def _top_level_imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_toothseg_has_no_web_or_queue_imports():
    offenders = []
    for path in sorted((ROOT / "toothseg").rglob("*.py")):
        if path.name in ALLOWED_FILES:
            continue
        bad = _top_level_imports(path) & set(FORBIDDEN)
        if bad:
            offenders.append(f"{path.relative_to(ROOT)}: {sorted(bad)}")
    assert not offenders, offenders


def test_import_toothseg_pulls_no_torch_or_server():
    code = (
        "import sys, toothseg, toothseg.auto.pipeline, toothseg.cli, toothseg.auto.inference;"
        "bad=[m for m in ('torch','fastapi','celery','service','worker') if m in sys.modules];"
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
