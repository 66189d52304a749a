"""Write the app's OpenAPI document:
``python -m toothseg_service.openapi_export [--check] [PATH]``.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

DEFAULT = Path(__file__).resolve().parents[1] / "openapi" / "openapi.json"


def render() -> str:
    from toothseg_jobs.settings import ServiceSettings
    from toothseg_service.app import create_app

    with tempfile.TemporaryDirectory() as tmp:
        # fixed settings: the document must not depend on the exporting machine's env
        # the published document describes a deployment with auth on (bearerAuth declared)
        settings = ServiceSettings.model_validate(
            {"data_dir": tmp, "auth_enabled": True, "api_keys": ["0" * 64]}
        )
        app = create_app(settings, start_workers=False)
        doc = app.openapi()
    return json.dumps(doc, indent=2, sort_keys=True) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    check = "--check" in argv
    paths = [a for a in argv if not a.startswith("--")]
    path = Path(paths[0]) if paths else DEFAULT
    text = render()
    if check:
        if not path.exists() or path.read_text() != text:
            print(
                f"{path} is stale; run: python -m toothseg_service.openapi_export", file=sys.stderr
            )
            return 1
        print(f"{path} is up to date")
        return 0
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
