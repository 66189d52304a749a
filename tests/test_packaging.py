"""The distribution lists every package folder and ships the model where the pipeline looks."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_folder_is_listed():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(cfg["packages"])
    found = set()
    for top in ("toothseg", "service", "worker"):
        for init in (ROOT / top).rglob("__init__.py"):
            found.add(".".join(init.parent.relative_to(ROOT).parts))
    assert found <= listed, sorted(found - listed)
    assert cfg["package-dir"]["toothseg_models"] == "models"


def test_models_package_resolves_to_models_folder():
    import toothseg_models

    assert Path(toothseg_models.MODEL_PATH).parent.resolve() == (ROOT / "models").resolve()
