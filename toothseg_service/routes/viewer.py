"""``/viewer``: the static viewer page (toothseg_service/viewer/) and the FDI legend it colours
with.

The page and its files are public (the guard asks for a key only under ``/v1/``); every API
call the page makes carries the key typed into it.  Only the files shipped in
``toothseg_service/viewer/`` are served, from a list fixed at import time, with a strict CSP:
scripts,
styles and requests from this origin only, no inline script.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import APIRouter
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse

from toothseg_jobs.problems import ProblemError

VIEWER_DIR = Path(__file__).resolve().parents[1] / "viewer"
_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".txt": "text/plain; charset=utf-8",
    ".png": "image/png",
}
CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
    "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
HEADERS = {
    "Content-Security-Policy": CSP,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-cache",
}
FILES: dict[str, Path] = {
    p.relative_to(VIEWER_DIR).as_posix(): p
    for p in sorted(VIEWER_DIR.rglob("*"))
    if p.is_file() and p.suffix in _TYPES
}

router = APIRouter(include_in_schema=False)


def legend() -> dict[str, Any]:
    """The colours of every FDI code (0 = gum, 11-48) as 8-bit sRGB, from
    ``toothseg.auto.fdi.fdi_color``
    (the GLB's ``COLOR_0`` and ``extras.fdi_legend`` use the same function)."""
    from toothseg.auto.fdi import fdi_color

    codes = [0] + [10 * q + p for q in (1, 2, 3, 4) for p in range(1, 9)]
    return {"colors": {str(c): list(fdi_color(c)) for c in codes}, "unknown": list(fdi_color(99))}


@router.get("/viewer")
def viewer_page() -> FileResponse:
    return FileResponse(FILES["index.html"], media_type=_TYPES[".html"], headers=HEADERS)


@router.get("/viewer/")
def viewer_slash() -> RedirectResponse:
    return RedirectResponse("/viewer", status_code=308)


@router.get("/viewer/legend.json")
def viewer_legend() -> JSONResponse:
    return JSONResponse(legend(), headers=HEADERS)


@router.get("/viewer/{name:path}")
def viewer_file(name: str) -> FileResponse:
    path = FILES.get(name)
    if path is None:
        raise ProblemError(404, f"no viewer file {name!r}", code="not-found")
    return FileResponse(path, media_type=_TYPES[path.suffix], headers=HEADERS)
