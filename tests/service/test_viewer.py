"""The viewer page at /viewer (issue 16, item 7), in a real browser against a real server.

The browser is Debian's ``/usr/bin/chromium``, driven headless by playwright-python (never a
downloaded browser), with SwiftShader for WebGL.  The server is the real embedded service
(uvicorn subprocess, worker process, shipped model) with auth on, so the page's API-key
field is exercised too.  Under ``CI=true`` a missing browser fails these tests; elsewhere
they skip with the install command.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import os
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from toothseg.auto.fdi import fdi_color
from toothseg.eval.click_simulation import interproximal_point
from toothseg.eval.synthetic import SyntheticJaw, make_jaw
from toothseg_service.testing import ServerProcess, model_for_tests, poll, upload, write_scan

ROOT = Path(__file__).resolve().parents[2]
VENDOR = ROOT / "toothseg_service" / "viewer" / "vendor"
TOOL = ROOT / "tools" / "viewer"
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--use-angle=swiftshader",
    "--use-gl=angle",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
    "--disable-dev-shm-usage",
]
IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")
KEY = "viewer-test-key-5f1c0a9e"
AUTH = {"Authorization": f"Bearer {KEY}"}
N_FACES, SEED = 12000, 0
VIEWPORT = {"width": 1280, "height": 800}


def _missing(why: str) -> None:
    if IN_CI:
        pytest.fail(f"the viewer's browser test must run in CI: {why}")
    pytest.skip(why)


@pytest.fixture(scope="module")
def jaw() -> SyntheticJaw:
    return make_jaw(jaw="lower", n_faces=N_FACES, seed=SEED)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory):
    d = tmp_path_factory.mktemp("viewer")
    srv = ServerProcess(
        {
            "TOOTHSEG_DATA_DIR": d / "data",
            "TOOTHSEG_MODEL_PATH": model_for_tests(d),
            "TOOTHSEG_WORKERS": 1,
            "TOOTHSEG_AUTH_ENABLED": "true",
            "TOOTHSEG_API_KEYS": hashlib.sha256(KEY.encode()).hexdigest(),
        },
        d / "server.log",
    )
    srv.scan = write_scan(d / "lower_jaw.ply", n_faces=N_FACES, seed=SEED)  # type: ignore[attr-defined]
    srv.small = write_scan(d / "small_jaw.ply", n_faces=4000, seed=3)  # type: ignore[attr-defined]
    srv.start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def client(server: ServerProcess):
    with httpx.Client(base_url=server.url, timeout=60.0, headers=AUTH) as c:
        yield c


@pytest.fixture(scope="module")
def job(server: ServerProcess, client: httpx.Client) -> dict[str, Any]:
    """A finished job of the synthetic jaw, with its JSON and GLB as the API serves them."""
    r = upload(client, server.scan, jaw="lower")  # type: ignore[attr-defined]
    assert r.status_code == 202, r.text
    done = poll(client, r.json()["id"], timeout_s=180)
    assert done["state"] == "succeeded", done
    base = f"/v1/jobs/{done['id']}/result"
    done["json_bytes"] = client.get(base, params={"format": "json"}).content
    done["glb_bytes"] = client.get(base, params={"format": "glb"}).content
    done["doc"] = json.loads(done["json_bytes"])
    return done


@pytest.fixture(scope="module")
def browser():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _missing("playwright is not installed (it is in the 'dev' extra)")
    if not CHROMIUM.exists():
        _missing(f"no {CHROMIUM} (install it with: apt-get install -y chromium chromium-driver)")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture()
def page(browser, server: ServerProcess):
    context = browser.new_context(viewport=VIEWPORT, accept_downloads=True)
    pg = context.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda exc: errors.append(str(exc)))
    # script errors fail the test; the browser's own note on each 401/422 the test provokes does not
    pg.on(
        "console",
        lambda m: (
            errors.append(m.text)
            if m.type == "error" and not m.text.startswith("Failed to load resource")
            else None
        ),
    )
    pg.errors = errors  # type: ignore[attr-defined]
    yield pg
    context.close()


def open_job(page, server: ServerProcess, job_id: str) -> None:
    """``/viewer?job=ID``: the first try is refused (no key yet); typing the key loads the job."""
    page.goto(f"{server.url}/viewer?job={job_id}")
    page.wait_for_function("() => document.body.dataset.phase === 'error'", timeout=30_000)
    assert "API key" in page.inner_text("#status")
    page.fill("#apikey", KEY)
    page.dispatch_event("#apikey", "change")
    page.wait_for_function("() => document.body.dataset.phase === 'ready'", timeout=60_000)
    page.wait_for_function("() => window.toothsegViewer.state.frames > 0")


def screen_of(page, point: Any) -> tuple[float, float]:
    xy = page.evaluate("p => window.toothsegViewer.project(p)", [float(x) for x in point])
    return float(xy["x"]), float(xy["y"])


def gap_point(jaw: SyntheticJaw, a: int, b: int) -> np.ndarray:
    p = interproximal_point(jaw.mesh.vertices, jaw.mesh.faces, jaw.labels, a, b)
    assert p is not None, f"teeth {a} and {b} do not touch"
    return np.asarray(p, float)


def canvas_pixels(page) -> np.ndarray:
    from PIL import Image

    png = page.locator("#canvas").screenshot()
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)


def colour_counts(pixels: np.ndarray, codes: list[int], tol: int = 12) -> dict[int, int]:
    """Pixels within ``tol`` (per channel) of each code's legend colour.  The lower jaw's legend
    colours are at least 39 apart, and a surface facing the camera shows its colour exactly."""
    flat = pixels.reshape(-1, 3)
    return {
        c: int((np.abs(flat - np.asarray(fdi_color(c))).max(axis=1) <= tol).sum()) for c in codes
    }


# ------------------------------------------------------------------ the route itself


def test_page_is_public_and_its_files_are_locked_down(server: ServerProcess) -> None:
    with httpx.Client(base_url=server.url, timeout=30.0) as anon:
        r = anon.get("/viewer")
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        csp = r.headers["content-security-policy"]
        assert (
            "script-src 'self'" in csp
            and "connect-src 'self'" in csp
            and "default-src 'none'" in csp
        )
        assert "unsafe-inline" not in csp
        assert r.headers["x-content-type-options"] == "nosniff"
        assert '<script type="module" src="/viewer/viewer.js">' in r.text
        for name in (
            "viewer.js",
            "glb.js",
            "viewer.css",
            "vendor/three.module.js",
            "vendor/three.core.js",
            "vendor/OrbitControls.js",
        ):
            f = anon.get(f"/viewer/{name}")
            assert f.status_code == 200, name
            want = "text/css" if name.endswith(".css") else "text/javascript"
            assert f.headers["content-type"].startswith(want), (name, f.headers["content-type"])
            assert f.headers["content-security-policy"] == csp
        assert anon.get("/viewer/vendor/LICENSE-three.txt").text.startswith("The MIT License")
        # only the shipped files: no traversal, no other paths
        for bad in (
            "nope.js",
            "../app.py",
            "..%2Fapp.py",
            "vendor/../../app.py",
            "vendor/VERSION.py",
        ):
            nf = anon.get(f"/viewer/{bad}")
            assert nf.status_code == 404, bad
            assert nf.headers["content-type"].startswith("application/problem+json")
        # the legend the page paints with is toothseg.auto.fdi.fdi_color, for every code
        legend = anon.get("/viewer/legend.json").json()
        codes = [0] + [10 * q + p for q in (1, 2, 3, 4) for p in range(1, 9)]
        assert legend["colors"] == {str(c): list(fdi_color(c)) for c in codes}
        assert legend["unknown"] == list(fdi_color(99))
        # the hardening is unchanged around it: the API still wants the key before the body,
        # and a GET on the page has the small body limit
        r = anon.post(
            "/v1/jobs",
            content=b"x" * 10,
            headers={"content-type": "multipart/form-data; boundary=x"},
        )
        assert r.status_code == 401
        big = anon.request("GET", "/viewer", content=b"x" * (2 * 1024 * 1024))
        assert big.status_code == 413
        assert anon.post("/viewer").status_code == 405
    assert "/viewer" not in json.dumps(httpx.get(f"{server.url}/openapi.json").json()["paths"])


def test_vendored_three_is_the_pinned_npm_package() -> None:
    pin = json.loads((TOOL / "package.json").read_text())["dependencies"]["three"]
    lock = json.loads((TOOL / "package-lock.json").read_text())["packages"]["node_modules/three"]
    assert lock["version"] == pin == (VENDOR / "VERSION").read_text().strip()
    assert f"REVISION = '{pin.split('.')[1]}'" in (VENDOR / "three.core.js").read_text()
    assert "MIT License" in (VENDOR / "LICENSE-three.txt").read_text()
    src = TOOL / "node_modules" / "three"
    if not (src / "package.json").exists():
        _missing(
            f"three is not installed in {TOOL.relative_to(ROOT)} (npm ci --prefix tools/viewer)"
        )
    assert json.loads((src / "package.json").read_text())["version"] == pin
    for name in ("three.module.js", "three.core.js"):
        assert (VENDOR / name).read_bytes() == (src / "build" / name).read_bytes(), name
    orbit = (src / "examples/jsm/controls/OrbitControls.js").read_text()
    assert (VENDOR / "OrbitControls.js").read_text() == orbit.replace(
        "from 'three';", "from './three.module.js';"
    )
    assert (VENDOR / "LICENSE-three.txt").read_bytes() == (src / "LICENSE").read_bytes()


# ------------------------------------------------------------------ in the browser


def test_a_finished_job_is_drawn_in_its_legend_colours(
    page, server: ServerProcess, job, jaw
) -> None:
    open_job(page, server, job["id"])
    doc = job["doc"]
    teeth = {t["fdi"]: t for t in doc["teeth"]}
    assert len(teeth) >= 8, teeth
    # the table: one row per tooth, with the JSON's area (the page sums its own faces)
    rows = page.eval_on_selector_all(
        "#teeth tbody tr",
        "rows => rows.map(r => [Number(r.dataset.fdi), Number(r.cells[2].textContent),"
        " Number(r.cells[3].textContent), r.cells[5].textContent])",
    )
    assert [r[0] for r in rows] == sorted(teeth)
    for fdi, area, nverts, source in rows:
        assert area == pytest.approx(teeth[fdi]["area_mm2"], abs=0.15), fdi
        assert nverts == teeth[fdi]["vertex_count"] and source == "automatic"
    assert page.eval_on_selector(
        "#teeth", "t => t.classList.contains('noconf')"
    )  # no confidence in the JSON
    legend = page.eval_on_selector_all("#legend li", "ls => ls.map(l => Number(l.dataset.fdi))")
    assert legend == [0, *sorted(teeth)]
    # the 3D canvas (not the legend swatches) shows every tooth's legend colour, and the gum's
    pixels = canvas_pixels(page)
    counts = colour_counts(pixels, [0, *teeth])
    assert counts[0] > 2000, counts
    for fdi in teeth:
        assert counts[fdi] > 40, (fdi, sorted(counts.items()))
    # an absent tooth's colour (distinct from all present) is nowhere on it
    present = np.asarray([fdi_color(c) for c in [0, *teeth]])
    absent = [
        c
        for c in (11, 14, 21, 26)
        if np.abs(present - np.asarray(fdi_color(c))).max(axis=1).min() > 24
    ]
    assert absent and all(n < 20 for n in colour_counts(pixels, absent).values())
    # hovering over the top of a tooth names it
    v = jaw.mesh.vertices
    for fdi in (36, 44, 31):
        if fdi not in teeth:
            continue
        ids = np.flatnonzero(np.asarray(doc["labels"]) == fdi)
        top = v[ids[np.argmax(v[ids, 2])]]
        x, y = screen_of(page, top)
        page.mouse.move(x, y)
        page.wait_for_function(
            f"() => document.getElementById('hover').dataset.fdi === '{fdi}'", timeout=10_000
        )
        assert page.inner_text("#hover") == f"tooth {fdi}"
        assert page.get_attribute(f"#teeth tr[data-fdi='{fdi}']", "class") == "active"
    # downloads are the API's own files
    for link, body in (("#dl-json", job["json_bytes"]), ("#dl-glb", job["glb_bytes"])):
        with page.expect_download() as dl:
            page.click(link)
        path = dl.value.path()
        assert Path(path).read_bytes() == body, link
        assert dl.value.suggested_filename.startswith("lower_jaw.")
    assert page.errors == []  # type: ignore[attr-defined]
    shot = os.environ.get("TOOTHSEG_VIEWER_SCREENSHOT")
    if shot:  # docs/viewer.png is made this way
        page.screenshot(path=shot)


def test_two_clicks_cut_a_tooth_and_a_corrected_number_is_saved(
    page, server: ServerProcess, client: httpx.Client, job, jaw
) -> None:
    open_job(page, server, job["id"])
    page.click("#cut")
    assert page.get_attribute("#cut", "class") == "on"
    # clicks across the arch are no tooth: the API's reason is shown and the clicks are cleared
    page.mouse.click(*screen_of(page, gap_point(jaw, 45, 44)))
    with page.expect_response(lambda r: r.url.endswith("/partitions"), timeout=120_000) as bad:
        page.mouse.click(*screen_of(page, gap_point(jaw, 35, 34)))
    assert bad.value.status == 422 and bad.value.json()["type"].endswith("/invalid-clicks")
    page.wait_for_function(
        "() => document.getElementById('editinfo').textContent.startsWith('No tooth')"
    )
    assert page.evaluate("window.toothsegViewer.state.clicks.length") == 0
    a, b = screen_of(page, gap_point(jaw, 45, 44)), screen_of(page, gap_point(jaw, 44, 43))
    page.mouse.click(*a)
    page.wait_for_function("() => window.toothsegViewer.state.clicks.length === 1")
    with page.expect_response(lambda r: r.url.endswith("/partitions"), timeout=120_000) as resp:
        page.mouse.click(*b)
    r = resp.value
    assert r.status == 200, r.text()
    assert r.request.headers["authorization"] == f"Bearer {KEY}"
    cut = r.json()
    ids = np.asarray(cut["vertices"])
    assert ids.size > 20
    assert float((jaw.labels[ids] == 44).mean()) > 0.6
    page.wait_for_function("() => window.toothsegViewer.state.lastPartition !== null")
    fdi = page.evaluate(
        "window.toothsegViewer.state.teeth.find(t => t.source === 'interactive').fdi"
    )
    assert fdi == (cut["fdi"] if cut["fdi"] else 44)
    assert "Cut tooth" in page.inner_text("#editinfo")
    # the mesh job came from the viewer, as the same tenant
    mesh_id = page.evaluate("window.toothsegViewer.state.meshId")
    assert client.get(f"/v1/meshes/{mesh_id}").json()["state"] == "succeeded"

    # correct a number: tooth 47 is really 48
    labels = np.asarray(job["doc"]["labels"])
    assert (labels == 47).any() and not (labels == 48).any()
    page.fill("#teeth tr[data-fdi='47'] input.fdi", "48")
    page.press("#teeth tr[data-fdi='47'] input.fdi", "Enter")
    page.wait_for_selector("#teeth tr[data-fdi='48']")
    assert page.locator("#teeth tr[data-fdi='47']").count() == 0
    assert page.inner_text("#teeth tr[data-fdi='48'] td.source") == "corrected"
    # a number of the other jaw is refused
    page.fill("#teeth tr[data-fdi='46'] input.fdi", "16")
    page.press("#teeth tr[data-fdi='46'] input.fdi", "Enter")
    page.wait_for_function(
        "() => document.getElementById('editinfo').textContent.includes('not a tooth')"
    )
    assert page.locator("#teeth tr[data-fdi='46']").count() == 1
    with page.expect_response(
        lambda r: r.url.endswith("/labels") and r.request.method == "PUT"
    ) as put:
        page.click("#save")
    assert put.value.status == 200, put.value.text()
    page.wait_for_function(
        "() => document.getElementById('editinfo').textContent.startsWith('Saved')"
    )
    saved = client.get(f"/v1/meshes/{mesh_id}/labels")
    assert saved.status_code == 200
    got = np.asarray(saved.json()["labels"])
    assert got.shape == labels.shape
    assert (got[ids] == fdi).all()  # the cut tooth
    moved = (labels == 47) & ~np.isin(np.arange(labels.size), ids)
    assert moved.any() and (got[moved] == 48).all() and not (got == 47).any()  # the correction
    keep = ~np.isin(labels, [47, fdi]) & ~np.isin(np.arange(labels.size), ids)
    assert (got[keep] == labels[keep]).all()  # everything else as the job labelled it
    assert not page.get_attribute("#dl-labels", "class").count("disabled")
    assert page.errors == []  # type: ignore[attr-defined]


def test_a_scan_opened_by_picker_or_dropped_is_segmented_and_shown(
    page, server: ServerProcess, client
) -> None:
    page.goto(f"{server.url}/viewer")
    page.fill("#apikey", KEY)
    page.evaluate("""() => { window.phases = [];
        new MutationObserver(() => window.phases.push(document.body.dataset.phase))
            .observe(document.body, {attributes: true, attributeFilter: ['data-phase']}); }""")
    page.set_input_files("#file", str(server.small))  # type: ignore[attr-defined]
    page.wait_for_function("() => document.body.dataset.phase === 'ready'", timeout=120_000)
    phases = page.evaluate("window.phases")
    assert phases[0] == "uploading" and phases[-1] == "ready", phases
    assert {"queued", "running"} & set(phases), phases
    job_id = page.evaluate("new URLSearchParams(location.search).get('job')")
    assert client.get(f"/v1/jobs/{job_id}").json()["state"] == "succeeded"
    assert page.evaluate("document.getElementById('progress').value") == 1
    assert page.locator("#teeth tbody tr").count() >= 4
    # drag and drop the same scan onto the view: a new job
    data = base64.b64encode(Path(server.small).read_bytes()).decode()  # type: ignore[attr-defined]
    page.evaluate(
        """b64 => { const bytes = Uint8Array.from(atob(b64), c => c.charCodeAt(0));
        const dt = new DataTransfer(); dt.items.add(new File([bytes], 'dropped.ply'));
        document.getElementById('view').dispatchEvent(
            new DragEvent('drop', {dataTransfer: dt, bubbles: true})); }""",
        data,
    )
    page.wait_for_function(
        f"() => new URLSearchParams(location.search).get('job') !== '{job_id}'", timeout=30_000
    )
    page.wait_for_function("() => document.body.dataset.phase === 'ready'", timeout=120_000)
    dropped = page.evaluate("new URLSearchParams(location.search).get('job')")
    assert client.get(f"/v1/jobs/{dropped}").json()["input"]["format"] == "ply"
    assert page.evaluate("window.toothsegViewer.state.result.id_patient") == "dropped"
    assert page.errors == []  # type: ignore[attr-defined]


def test_the_wheel_ships_the_page_and_its_vendored_files(tmp_path: Path) -> None:
    import subprocess
    import sys
    import zipfile

    from toothseg_service.routes.viewer import FILES

    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(tmp_path),
            str(ROOT),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (wheel,) = tmp_path.glob("toothseg-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    served = {f"toothseg_service/viewer/{n}" for n in FILES}
    assert {
        "toothseg_service/viewer/index.html",
        "toothseg_service/viewer/vendor/three.module.js",
    } <= served
    assert served <= names, sorted(served - names)
    assert (
        "toothseg_service/viewer/vendor/LICENSE-three.txt" in names
        and "toothseg_service/routes/viewer.py" in names
    )
