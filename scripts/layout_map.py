"""The package-layout move map of issue 11, and a rewriter for code written against the old layout.

``MODULES`` maps every old module path to its new one; ``SYMBOLS`` maps a name that moved
to another module (``old.module.name -> new.module``). Run

    python scripts/layout_map.py FILE_OR_DIR ...          # rewrite in place
    python scripts/layout_map.py --check FILE_OR_DIR ...  # list what would change, exit 1 if any

to rewrite ``import`` / ``from ... import`` statements (also function-local ones) and every
dotted module path in code, strings and docs (``toothseg.pipeline`` ->
``toothseg.auto.pipeline``, ``service.app:app`` -> ``toothseg_service.app:app``), and the
file paths (``toothseg/pipeline.py`` -> ``toothseg/auto/pipeline.py``). The rewrite is
idempotent: no new path contains an old one.

``python scripts/layout_map.py --moves`` prints ``old_path new_path`` per moved file, for
moving files that another branch added at an old place (``git mv``).

Merging a branch written against the old layout (what issue 11's own merge of main did)::

    git merge --no-commit --no-ff BRANCH          # note the conflicted files, then
    git merge --abort && git merge --no-commit -X theirs BRANCH
    python scripts/layout_map.py --moves | while read a b; do [ -f "$a" ] && git mv "$a" "$b"; done
    python scripts/layout_map.py toothseg toothseg_jobs toothseg_service toothseg_worker \
        tests benchmarks docs README.md docker
    .venv/bin/ruff check --fix --select I,F401 .

Most conflicts are import lines (ours rewritten, theirs edited), which ``-X theirs`` plus
the rewrite resolves; ``-X theirs`` drops *our* side of every conflicting hunk, so review
each file of the first step's list (``git diff ORIG_HEAD -- FILE``) for lost changes.
"""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

#: old module -> new module (whole-module moves)
MODULES: dict[str, str] = {
    # io: every file format read (mesh and volume); the writers of a result stay in
    # toothseg.export, beside toothseg.segmentation (they need normals and FDI colours)
    "toothseg.mesh_io": "toothseg.io.mesh_io",
    "toothseg.io.export": "toothseg.export",
    "toothseg.ct.volume_io": "toothseg.io.volume",
    # geometry: mesh primitives, curvature, repair
    "toothseg.curvature": "toothseg.geometry.curvature",
    "toothseg.repair": "toothseg.geometry.repair",
    # auto: the automatic segmentation of a whole scan (``toothseg.segment`` is the function)
    "toothseg.trim": "toothseg.auto.trim",
    "toothseg.parameterize": "toothseg.auto.parameterize",
    "toothseg.geometry_image": "toothseg.auto.geometry_image",
    "toothseg.inference": "toothseg.auto.inference",
    "toothseg.decode": "toothseg.auto.decode",
    "toothseg.backproject": "toothseg.auto.backproject",
    "toothseg.refine": "toothseg.auto.refine",
    "toothseg.fdi": "toothseg.auto.fdi",
    "toothseg.proxy": "toothseg.auto.proxy",
    "toothseg.pipeline": "toothseg.auto.pipeline",
    "toothseg.fdi_model": "toothseg.auto.fdi_model",  # issue 12
    # interactive: the two-click partition
    "toothseg.partition_context": "toothseg.interactive.context",
    "toothseg.partition_constraints": "toothseg.interactive.constraints",
    "toothseg.harmonic_field": "toothseg.interactive.field",
    "toothseg.isoloops": "toothseg.interactive.isoloops",
    "toothseg.lingual": "toothseg.interactive.lingual",
    "toothseg.partition": "toothseg.interactive.partition",
    "toothseg.partition_checks": "toothseg.interactive.checks",  # issue 17
    # eval: scoring and test data; production never imports it
    "toothseg.metrics": "toothseg.eval.metrics",
    "toothseg.synthetic": "toothseg.eval.synthetic",
    "toothseg.click_simulation": "toothseg.eval.click_simulation",
    "toothseg.variants": "toothseg.eval.variants",
    # the server: API, worker and the core both share (importing neither)
    "service.settings": "toothseg_jobs.settings",
    "service.storage": "toothseg_jobs.storage",
    "service.store.base": "toothseg_jobs.store.base",
    "service.store.redis": "toothseg_jobs.store.redis",
    "service.store.sqlite": "toothseg_jobs.store.sqlite",
    "service.store": "toothseg_jobs.store",
    "service.views": "toothseg_jobs.views",
    "service.routes.common": "toothseg_service.routes.common",
    "service.routes.health": "toothseg_service.routes.health",
    "service.routes.jobs": "toothseg_service.routes.jobs",
    "service.routes.meshes": "toothseg_service.routes.meshes",
    "service.routes.metrics": "toothseg_service.routes.metrics",
    "service.routes.viewer": "toothseg_service.routes.viewer",
    "service.routes": "toothseg_service.routes",
    "service.app": "toothseg_service.app",
    "service.auth": "toothseg_service.auth",
    "service.context": "toothseg_service.context",
    "service.dispatch": "toothseg_service.dispatch",
    "service.guard": "toothseg_service.guard",
    "service.metrics": "toothseg_service.metrics",
    "service.openapi_export": "toothseg_service.openapi_export",
    "service.problems": "toothseg_service.problems",
    "service.schemas": "toothseg_service.schemas",
    "service.server": "toothseg_service.server",
    "service.sniff": "toothseg_service.sniff",
    "service.sweeper": "toothseg_service.sweeper",
    "service.testing": "toothseg_service.testing",
    "service.upload": "toothseg_service.upload",
    "service.waiting": "toothseg_service.waiting",
    "service": "toothseg_service",
    "worker.callbacks": "toothseg_jobs.callbacks",
    "worker.celery": "toothseg_worker.celery",
    "worker.maintenance": "toothseg_jobs.maintenance",
    "worker.pool": "toothseg_worker.pool",
    "worker.runner": "toothseg_worker.runner",
    "worker.tasks": "toothseg_worker.tasks",
    "worker": "toothseg_worker",
    # names this branch used for a while
    "toothseg_worker.callbacks": "toothseg_jobs.callbacks",
    "toothseg_worker.maintenance": "toothseg_jobs.maintenance",
}

#: old ``module.name`` -> new module, for names that left their module
SYMBOLS: dict[str, str] = {
    # problem documents are built without FastAPI, in the core the worker shares
    "service.problems.problem": "toothseg_jobs.problems",
    "service.problems.ProblemError": "toothseg_jobs.problems",
    "service.problems.PROBLEM_BASE": "toothseg_jobs.problems",
    "service.problems.PROBLEM_MEDIA_TYPE": "toothseg_jobs.problems",
    "service.problems.STATUS_OF_CODE": "toothseg_jobs.problems",
    # one mesh-topology module (geometry.topology) and one label-transfer module (geometry.labels)
    "toothseg.curvature.EdgeTopology": "toothseg.geometry.topology",
    "toothseg.curvature.edge_topology": "toothseg.geometry.topology",
    "toothseg.refine.mesh_edges": "toothseg.geometry.topology",
    "toothseg.refine.DualGraph": "toothseg.geometry.topology",
    "toothseg.refine.dual_graph": "toothseg.geometry.topology",
    "toothseg.metrics.face_areas": "toothseg.geometry.topology",
    "toothseg.metrics.face_labels_from_vertex_labels": "toothseg.geometry.labels",
    "toothseg.refine.vertex_labels_from_face_labels": "toothseg.geometry.labels",
    "toothseg.refine.crease_curvature": "toothseg.geometry.curvature",
    "toothseg.curvature.vertex_normals": "toothseg.geometry.topology",
    "toothseg.ct.fusion.vertex_normals": "toothseg.geometry.topology",  # issue 14's copy
    # repair.py held three things: plausibility checks, repair, label propagation
    "toothseg.repair.validate_scan": "toothseg.geometry.validate",
    "toothseg.repair.MIN_FACES": "toothseg.geometry.validate",
    "toothseg.repair.MIN_DIAGONAL_MM": "toothseg.geometry.validate",
    "toothseg.repair.MAX_DIAGONAL_MM": "toothseg.geometry.validate",
    "toothseg.repair.MIN_CURVATURE_BALANCE": "toothseg.geometry.validate",
    "toothseg.repair._curvature_balance": "toothseg.geometry.validate",
    "toothseg.repair.propagate_labels": "toothseg.geometry.labels",
    # paper 000's vertex-level research paths leave production
    "toothseg.refine.refine": "toothseg.eval.vertex_level",
    "toothseg.refine.DEFAULT_BAND_MM": "toothseg.eval.vertex_level",
    "toothseg.backproject.image_to_vertices": "toothseg.eval.vertex_level",
    # job transitions both the API (reaper, callback pump) and the workers need
    "worker.runner.recover_dead_job": "toothseg_jobs.maintenance",
    "worker.runner.callback_payload": "toothseg_jobs.maintenance",
    "worker.runner.callback_lease_s": "toothseg_jobs.maintenance",
    "worker.runner.deliver_job_callback": "toothseg_jobs.maintenance",
    # the queue's names and Celery configuration: the API sends by name, the worker consumes
    "worker.celery.make_celery": "toothseg_jobs.queue",
    "worker.celery.SEGMENT_TASK": "toothseg_jobs.queue",
    "worker.celery.CALLBACK_TASK": "toothseg_jobs.queue",
    "worker.celery.QUEUE": "toothseg_jobs.queue",
    # the embedded pool is handed to the app by the launcher (toothseg.serve)
    "service.app.app_factory": "toothseg.serve",
    # the modules over 500 lines split along their seams (toothseg.cli, toothseg.client and
    # toothseg.eval.metrics re-export what moved; these do not)
    **{
        f"toothseg.training.dataset.{name}": "toothseg.training.dataset_targets"
        for name in (
            "pixel_fdi",
            "downsample_labels",
            "downsample_image",
            "TargetConfig",
            "make_targets",
            "Arrays",
            "load_arrays",
        )
    },
    "toothseg.training.dataset.build_synthetic_cache": "toothseg.training.dataset_variants",
    "toothseg.training.dataset.build_variant_cache": "toothseg.training.dataset_variants",
    "toothseg.ct.phantom.phantom_from_label_map": "toothseg.ct.label_phantom",
}

#: old ``module.name`` -> new ``module.name``, for names that were renamed (the importing code
#: keeps its local name through ``as``)
RENAMES: dict[str, str] = {
    # one name per thing: repair's half-edge table is not geometry.topology's EdgeTopology
    "toothseg.repair.edge_topology": "toothseg.geometry.repair.repair_edges",
    "toothseg.repair.EdgeTopology": "toothseg.geometry.repair.RepairEdges",
    # face labels from vertex labels was written twice (repair, metrics): one function now
    "toothseg.repair.face_labels_from_vertices": (
        "toothseg.geometry.labels.face_labels_from_vertex_labels"
    ),
}

#: bare top-level names that are only rewritten inside import statements (never in prose)
_BARE = {"service", "worker"}


def _symbols() -> dict[str, str]:
    """SYMBOLS keyed by the old and by the new name of each symbol's old module."""
    out = dict(SYMBOLS)
    for key, target in SYMBOLS.items():
        mod, name = key.rsplit(".", 1)
        out[f"{_new_module(mod) or mod}.{name}"] = target
    return out


def _renames() -> dict[str, str]:
    """RENAMES keyed by the old and by the new name of each name's old module."""
    out = dict(RENAMES)
    for key, target in RENAMES.items():
        mod, name = key.rsplit(".", 1)
        out[f"{_new_module(mod) or mod}.{name}"] = target
    return out


def _new_module(old: str) -> str | None:
    """The new path of module ``old`` (or of a submodule of a moved package), or None."""
    if old in MODULES:
        return MODULES[old]
    for key in sorted(MODULES, key=len, reverse=True):
        if old.startswith(key + "."):
            return MODULES[key] + old[len(key) :]
    return None


def _rewrite_from_import(node: ast.ImportFrom, indent: str) -> str | None:
    mod = node.module or ""
    groups: dict[str, list[str]] = {}
    changed = False
    for alias in node.names:
        full = f"{mod}.{alias.name}"
        symbols = _symbols()
        renames = _renames()
        if full in renames:
            target, leaf = renames[full].rsplit(".", 1)
        elif full in symbols:
            target, leaf = symbols[full], alias.name
        elif (new_full := _new_module(full)) is not None:
            target, leaf = new_full.rsplit(".", 1)
        else:
            target, leaf = (_new_module(mod) or mod), alias.name
        bound = alias.asname or alias.name
        groups.setdefault(target, []).append(leaf if bound == leaf else f"{leaf} as {bound}")
        changed |= target != mod or leaf != alias.name
    if not changed:
        return None
    out = []
    for m, names in groups.items():
        line = f"{indent}from {m} import {', '.join(names)}"
        if len(line) > 100:
            body = "".join(f"{indent}    {n},\n" for n in names)
            line = f"{indent}from {m} import (\n{body}{indent})"
        out.append(line)
    return "\n".join(out)


def _rewrite_import(node: ast.Import, indent: str) -> str | None:
    parts, changed = [], False
    for alias in node.names:
        new = _new_module(alias.name)
        if new is not None:
            changed = True
            # ``import service.app`` binds ``service``; keep such code working with an alias only
            # when it was aliased, else bind the new top-level name
            parts.append(new + (f" as {alias.asname}" if alias.asname else ""))
        else:
            parts.append(alias.name + (f" as {alias.asname}" if alias.asname else ""))
    return f"{indent}import {', '.join(parts)}" if changed else None


def _dotted_pattern() -> re.Pattern[str]:
    keys = sorted((k for k in MODULES if "." in k), key=len, reverse=True)
    return re.compile(r"(?<![\w./-])(" + "|".join(re.escape(k) for k in keys) + r")(?![\w])")


def _path_pattern() -> tuple[re.Pattern[str], dict[str, str]]:
    paths = {}
    for old, new in MODULES.items():
        o, n = old.replace(".", "/"), new.replace(".", "/")
        if any(k.startswith(old + ".") for k in MODULES):
            paths[o + "/"] = n + "/"
        else:
            paths[o + ".py"] = n + ".py"
    keys = sorted(paths, key=len, reverse=True)
    return re.compile(r"(?<![\w.-])(" + "|".join(re.escape(k) for k in keys) + r")"), paths


def rewrite_text(text: str, python: bool = True) -> str:
    """Rewrite one file's text; ``python`` enables the statement-level pass."""
    if python:
        try:
            tree = ast.parse(text)
        except SyntaxError:
            tree = None
        if tree is not None:
            lines = text.splitlines(keepends=True)
            edits = []
            for node in ast.walk(tree):
                if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    indent = re.match(r"\s*", lines[node.lineno - 1]).group(0)
                    new = _rewrite_from_import(node, indent)
                elif isinstance(node, ast.Import):
                    indent = re.match(r"\s*", lines[node.lineno - 1]).group(0)
                    new = _rewrite_import(node, indent)
                else:
                    continue
                if new is not None:
                    edits.append(
                        (node.lineno, node.end_lineno or node.lineno, node.col_offset, new)
                    )
            for start, end, _col, new in sorted(edits, reverse=True):
                first = lines[start - 1]
                last = lines[end - 1]
                # keep anything after the statement on its last line (a comment)
                tail = last[len(last.rstrip("\n")) :]
                rest = ""
                for line in (last, first):  # a comment on ``from x import (`` stays there
                    stmt_end = _statement_end(line)
                    if stmt_end is not None:
                        rest = line[stmt_end:].rstrip("\n")
                        break
                lines[start - 1 : end] = [
                    "\n".join(_with_comment(part, rest) for part in new.split("\n"))
                    + (tail or "\n")
                ]
            text = "".join(lines)
    pat = _dotted_pattern()
    text = pat.sub(lambda m: MODULES[m.group(1)], text)
    ppat, paths = _path_pattern()
    text = ppat.sub(lambda m: paths[m.group(1)], text)
    # the Celery app: ``celery -A worker`` and its argv form ``"-A", "worker"``
    text = re.sub(r"(-A\s+)worker\b(?!\.)", r"\1toothseg_worker", text)
    text = re.sub(r"""(["']-A["'],\s*["'])worker(["'])""", r"\1toothseg_worker\2", text)
    return text


def _with_comment(part: str, comment: str) -> str:
    """A trailing comment goes on the ``from x import (`` line or on a one-line import."""
    inner = part.strip()
    return part if inner == ")" or inner.endswith(",") else part + comment


def _statement_end(line: str) -> int | None:
    """Index of a trailing ``  # comment`` on an import line, or None."""
    m = re.search(r"\s+#.*$", line.rstrip("\n"))
    return m.start() if m else None


_TEXT_SUFFIXES = {
    ".py",
    ".md",
    ".toml",
    ".yaml",
    ".yml",
    ".cfg",
    ".ini",
    ".txt",
    ".sh",
    ".json",
    ".html",
    "",
}


def _files(args: list[str]) -> list[Path]:
    out = []
    for a in args:
        p = Path(a)
        if p.is_dir():
            out += [
                q
                for q in sorted(p.rglob("*"))
                if q.is_file()
                and q.suffix in _TEXT_SUFFIXES
                and ".venv" not in q.parts
                and ".git" not in q.parts
                and "node_modules" not in q.parts
                and "vendor" not in q.parts
            ]
        elif p.is_file():
            out.append(p)
    return out


def moves() -> list[tuple[str, str]]:
    """``(old file, new file)`` per moved module file."""
    out = []
    for old, new in MODULES.items():
        if "." in old and not any(k.startswith(old + ".") for k in MODULES):
            out.append((old.replace(".", "/") + ".py", new.replace(".", "/") + ".py"))
    return out


def main(argv: list[str]) -> int:
    if argv[:1] == ["--moves"]:
        for old, new in moves():
            print(old, new)
        return 0
    check = argv[:1] == ["--check"]
    files = _files(argv[1:] if check else argv)
    changed = 0
    for f in files:
        try:
            text = f.read_text(encoding="utf-8")
        except (UnicodeDecodeError, OSError):
            continue
        new = rewrite_text(text, python=f.suffix == ".py")
        if new != text:
            changed += 1
            print(f"{'would rewrite' if check else 'rewrote'} {f}")
            if not check:
                f.write_text(new, encoding="utf-8")
    return 1 if (check and changed) else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
