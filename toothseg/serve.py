"""``toothseg serve``: the HTTP service with its embedded worker pool (or the API of a
scale-out deployment when ``TOOTHSEG_BROKER_URL`` is set).

This launcher is the one place where :mod:`toothseg` reaches into the server
(:mod:`toothseg_service`, :mod:`toothseg_worker`, :mod:`toothseg_jobs`), and it does so
lazily inside the functions: importing ``toothseg`` never imports the server.  It is also
where the API and the embedded worker pool meet: they never import each other.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    """The `toothseg serve` argument parser (onto ``parser`` when given)."""
    # the user-facing first paragraph of the docstring (the rest is for developers)
    p = parser or argparse.ArgumentParser(
        prog="toothseg serve", description=(__doc__ or "").split("\n\n")[0]
    )
    p.add_argument("--host", default=None, help="bind address (default 127.0.0.1, TOOTHSEG_HOST)")
    p.add_argument("--port", type=int, default=None, help="port (default 8000, TOOTHSEG_PORT)")
    p.add_argument(
        "--data-dir",
        type=Path,
        default=None,
        help="jobs, results and the SQLite store (TOOTHSEG_DATA_DIR)",
    )
    p.add_argument(
        "--workers", type=int, default=None, help="embedded worker processes (TOOTHSEG_WORKERS)"
    )
    p.add_argument("--model", type=Path, default=None, help="ONNX model (TOOTHSEG_MODEL_PATH)")
    p.add_argument(
        "--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"]
    )
    return p


def check_server_extra() -> None:
    """Import what the ``server`` extra installs, before anything starts.

    :func:`run_server` imports uvicorn and the app only when it runs; this lets
    ``toothseg serve`` report a missing extra as one line instead of a traceback.

    Raises
    ------
    ImportError
        When FastAPI, uvicorn or the service's own imports are missing.
    """
    import fastapi  # noqa: F401
    import uvicorn  # noqa: F401

    import toothseg_service.app  # noqa: F401


def run_server(
    host: str | None = None,
    port: int | None = None,
    data_dir: str | Path | None = None,
    workers: int | None = None,
    model: str | Path | None = None,
    log_level: str = "info",
    **overrides: Any,
) -> None:
    """Run uvicorn with the ToothSeg app until interrupted; arguments override ``TOOTHSEG_*``."""
    import logging

    from toothseg_jobs.settings import ServiceSettings
    from toothseg_service.app import create_app
    from toothseg_service.server import run

    given = {
        "host": host,
        "port": port,
        "data_dir": data_dir,
        "workers": workers,
        "model_path": model,
    }
    settings = ServiceSettings(**{k: v for k, v in {**given, **overrides}.items() if v is not None})
    logging.basicConfig(
        level=getattr(logging, log_level.upper()),
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    app = create_app(settings, pool_factory=_pool_factory())
    run(app, settings, log_level)  # header/body timeouts, connection cap: toothseg_service.server


def _pool_factory() -> Any:
    """The embedded worker pool; the launcher composes API and worker, which never import
    each other.
    """
    from toothseg_worker.pool import EmbeddedPool

    return EmbeddedPool


def app_factory() -> Any:
    """``uvicorn --factory toothseg.serve:app_factory`` (settings from the environment)."""
    from toothseg_jobs.settings import ServiceSettings
    from toothseg_service.app import create_app

    return create_app(ServiceSettings(), pool_factory=_pool_factory())


def main(argv: list[str] | None = None) -> int:
    """Entry point of `toothseg serve`; returns the exit status."""
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        run_server(args.host, args.port, args.data_dir, args.workers, args.model, args.log_level)
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
