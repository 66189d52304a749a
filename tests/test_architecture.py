"""Layering, checked on every import statement (module level and inside functions).

Library: ``io <- geometry <- auto | interactive | ct``; the result (``segmentation``,
``export``) sits on ``auto``; ``eval`` and ``training`` may use the whole library, and
nothing in production imports ``eval``.  Server: the API (``toothseg_service``) and the
workers (``toothseg_worker``) share the core (``toothseg_jobs``) and never import each
other; the core imports neither, nor FastAPI.  The library reaches the server only through
its launcher ``toothseg.serve``, which only the CLI imports.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SERVER = ("toothseg_jobs", "toothseg_service", "toothseg_worker")
WEB = (
    "fastapi",
    "starlette",
    "uvicorn",
    "celery",
    "redis",
    "python_multipart",
    "prometheus_client",
)


def _layer(module: str) -> str:
    """The layer of a module path (``toothseg.auto.refine`` -> ``auto``)."""
    parts = module.split(".")
    if parts[0] != "toothseg":
        return parts[0]
    if len(parts) == 1 or parts[1] in ("errors", "types"):
        return "base"
    if parts[1] in ("io", "geometry", "auto", "interactive", "ct", "eval", "training"):
        return parts[1]
    if parts[1] == "config":  # PipelineSettings: the settings of toothseg.segment
        return "auto"
    if parts[1] in ("segmentation", "export"):
        return "result"
    return "app"  # cli, __main__, client, serve


LIBRARY = {
    "base",
    "io",
    "geometry",
    "auto",
    "interactive",
    "ct",
    "result",
    "eval",
    "training",
    "app",
}
ALLOWED: dict[str, set[str]] = {
    "base": {"base"},
    "io": {"base", "io"},
    "geometry": {"base", "io", "geometry"},
    "auto": {"base", "io", "geometry", "auto", "result", "toothseg_models"},
    "result": {"base", "io", "geometry", "auto", "result"},
    "interactive": {"base", "io", "geometry", "interactive"},
    "ct": {"base", "io", "geometry", "ct"},
    "eval": LIBRARY - {"app", "training"},
    "training": LIBRARY - {"app"} | {"toothseg_models"},
}
#: the crossings that remain, each named: the partition regrows a tooth with the automatic
#: stage's max-flow cut, checks FDI numbers with its code table and orients the jaw with
#: the trim's occlusal axis
EXCEPTIONS = {
    ("toothseg.interactive.partition", "toothseg.auto.refine"),
    ("toothseg.interactive.partition", "toothseg.auto.fdi"),
    ("toothseg.interactive.context", "toothseg.auto.trim"),
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """Every absolute module an import statement names (``from a import b`` gives
    ``a`` and ``a.b``, so a submodule imported by name counts)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
    return out


def _known(name: str) -> str | None:
    """``name`` cut to an existing module of the tree (drops imported function names)."""
    parts = name.split(".")
    while parts:
        cand = ROOT.joinpath(*parts)
        if cand.with_suffix(".py").exists() or (cand / "__init__.py").exists():
            return ".".join(parts)
        parts.pop()
    return None


def _graph() -> dict[str, set[str]]:
    graph = {}
    for top in ("toothseg", *SERVER):
        for path in sorted((ROOT / top).rglob("*.py")):
            mods = set()
            for name in _imports(path):
                if name.split(".")[0] in WEB:
                    mods.add(name.split(".")[0])
                elif (k := _known(name)) is not None:
                    mods.add(k)
            graph[_module_name(path)] = mods
    return graph


def test_library_layers():
    offenders = []
    for mod, deps in _graph().items():
        layer = _layer(mod)
        if mod.split(".")[0] != "toothseg" or layer == "app" or mod == "toothseg":
            continue  # the package's facade (toothseg.segment, toothseg.load_mesh) is the top
        for dep in deps:
            if dep.split(".")[0] not in ("toothseg", "toothseg_models") or dep == mod:
                continue
            if _layer(dep) not in ALLOWED[layer] and (mod, dep) not in EXCEPTIONS:
                offenders.append(f"{mod} ({layer}) imports {dep} ({_layer(dep)})")
    assert not offenders, "\n".join(sorted(offenders))


def test_every_named_exception_is_still_needed():
    graph = _graph()
    stale = [pair for pair in EXCEPTIONS if pair[1] not in graph.get(pair[0], set())]
    assert not stale, stale


def test_production_never_imports_eval():
    production = {"base", "io", "geometry", "auto", "interactive", "ct", "result"}
    offenders = []
    for mod, deps in _graph().items():
        if mod == "toothseg_service.testing":  # test and benchmark support (synthetic scans)
            continue
        is_prod = (mod.split(".")[0] == "toothseg" and _layer(mod) in production) or mod.split(".")[
            0
        ] in SERVER
        if is_prod:
            offenders += [f"{mod} imports {d}" for d in deps if _layer(d) == "eval"]
    assert not offenders, offenders


def test_api_worker_and_core_never_import_each_other():
    rules = {
        "toothseg_jobs": {"toothseg_service", "toothseg_worker", "fastapi", "starlette", "uvicorn"},
        "toothseg_service": {"toothseg_worker"},
        "toothseg_worker": {"toothseg_service", "fastapi", "starlette", "uvicorn"},
    }
    offenders = []
    for mod, deps in _graph().items():
        banned = rules.get(mod.split(".")[0])
        if banned:
            offenders += [f"{mod} imports {d}" for d in deps if d.split(".")[0] in banned]
    assert not offenders, offenders


def test_library_reaches_the_server_only_through_its_launcher():
    graph = _graph()
    offenders = []
    for mod, deps in graph.items():
        if mod.split(".")[0] != "toothseg" or mod == "toothseg.serve":
            continue
        bad = {d.split(".")[0] for d in deps} & set(SERVER + WEB)
        if bad:
            offenders.append(f"{mod}: {sorted(bad)}")
    assert not offenders, offenders
    importers_of_serve = {m for m, deps in graph.items() if "toothseg.serve" in deps}
    assert importers_of_serve <= {"toothseg.cli.entry"}, importers_of_serve
    # the CLI package (one module per sub-command group) is imported only by itself and
    # by ``python -m toothseg``
    importers_of_cli = {
        m
        for m, deps in graph.items()
        if not _in_package(m, "toothseg.cli") and any(_in_package(d, "toothseg.cli") for d in deps)
    }
    assert importers_of_cli <= {"toothseg.__main__"}, importers_of_cli


def _in_package(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def test_subpackages_that_split_a_module_are_found():
    """The checker sees the CLI and client packages' modules (a split module stays checked)."""
    graph = _graph()
    for mod in ("toothseg.cli.entry", "toothseg.cli.segment", "toothseg.client.sync"):
        assert mod in graph, mod
        assert _layer(mod) == "app"
    assert "toothseg.serve" in graph["toothseg.cli.entry"]


def test_the_checker_sees_a_violation(tmp_path):
    """The rules above can fail: a geometry module importing the automatic stage is caught."""
    assert _layer("toothseg.geometry.topology") == "geometry"
    assert "auto" not in ALLOWED["geometry"]
    bad = tmp_path / "bad.py"
    bad.write_text(
        "def f():\n    from toothseg.auto.refine import refine_faces\n", encoding="utf-8"
    )
    assert _known(next(iter(_imports(bad)))) in ("toothseg.auto.refine",)


def test_import_toothseg_pulls_no_torch_or_server():
    code = (
        "import sys, toothseg, toothseg.auto.pipeline, toothseg.cli, toothseg.client,"
        " toothseg.auto.inference;bad=[m for m in "
        "('torch','fastapi','celery','toothseg_service','toothseg_worker','toothseg_jobs')"
        " if m in sys.modules];print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_worker_process_never_imports_fastapi():
    """A worker (the runner and the Celery tasks) loads without the web stack."""
    code = (
        "import sys, toothseg_worker.runner, toothseg_worker.pool, toothseg_jobs.maintenance;"
        "print(','.join(m for m in ('fastapi','starlette','toothseg_service') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
