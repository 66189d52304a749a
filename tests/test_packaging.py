"""The distribution lists every package folder and ships the model where the pipeline looks."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_folder_is_listed():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(cfg["packages"])
    found = set()
    for top in ("toothseg", "toothseg_jobs", "toothseg_service", "toothseg_worker"):
        for init in (ROOT / top).rglob("__init__.py"):
            found.add(".".join(init.parent.relative_to(ROOT).parts))
    assert found <= listed, sorted(found - listed)
    assert cfg["package-dir"]["toothseg_models"] == "models"


def test_models_package_resolves_to_models_folder():
    import toothseg_models

    assert Path(toothseg_models.MODEL_PATH).parent.resolve() == (ROOT / "models").resolve()


def test_wheel_ships_the_openapi_document(tmp_path):
    """A wheel built from the tree holds ``toothseg_openapi/openapi.json``, identical to
    ``openapi/openapi.json``, and ``toothseg_openapi.OPENAPI_PATH`` finds it once installed
    (the wheel unpacked on ``sys.path``, outside the source tree)."""
    import shutil
    import subprocess
    import sys
    import zipfile

    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    for folder in (
        "toothseg",
        "toothseg_jobs",
        "toothseg_service",
        "toothseg_worker",
        "models",
        "openapi",
    ):
        shutil.copytree(ROOT / folder, src / folder, ignore=shutil.ignore_patterns("__pycache__"))
    out = tmp_path / "dist"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(out),
            str(src),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (wheel,) = out.glob("toothseg-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        assert "toothseg_openapi/openapi.json" in names
        assert "toothseg_openapi/__init__.py" in names
        assert (
            zf.read("toothseg_openapi/openapi.json")
            == (ROOT / "openapi" / "openapi.json").read_bytes()
        )
        assert "toothseg/client/__init__.py" in names
        assert "toothseg/client/sync.py" in names
        assert "toothseg/cli/entry.py" in names
        site = tmp_path / "site"
        zf.extractall(site)
    code = (
        "import json, toothseg_openapi as t; doc = t.load(); "
        "print(t.OPENAPI_PATH); print(doc['paths']['/v1/jobs']['post']['operationId'])"
    )
    run = subprocess.run(
        [sys.executable, "-I", "-c", f"import sys; sys.path.insert(0, {str(site)!r}); {code}"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        check=True,
    )
    path, op = run.stdout.split()
    assert path.startswith(str(site)) and op == "submitJob"
