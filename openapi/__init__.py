"""The service's OpenAPI document, installed as the package ``toothseg_openapi``.

``OPENAPI_PATH`` is ``openapi.json`` inside the installed package (the same file as
``openapi/openapi.json`` in the source tree, written by ``python -m service.openapi_export``),
for client generators that run where only the wheel is installed::

    python -c "import toothseg_openapi; print(toothseg_openapi.OPENAPI_PATH)"
"""

from __future__ import annotations

import json
from importlib.resources import files
from pathlib import Path
from typing import Any

OPENAPI_NAME = "openapi.json"


def _openapi_path() -> Path:
    try:
        return Path(str(files(__name__).joinpath(OPENAPI_NAME)))
    except (ModuleNotFoundError, TypeError):  # imported as a plain folder
        return Path(__file__).resolve().parent / OPENAPI_NAME


OPENAPI_PATH: Path = _openapi_path()


def load() -> dict[str, Any]:
    """The OpenAPI document as a dict."""
    doc: dict[str, Any] = json.loads(OPENAPI_PATH.read_text(encoding="utf-8"))
    return doc


__all__ = ["OPENAPI_NAME", "OPENAPI_PATH", "load"]
