"""Test and benchmark support: real servers and workers as subprocesses, scans, a tiny model.

Nothing here is mocked: :class:`ServerProcess` runs ``python -m toothseg.serve`` (uvicorn +
the embedded pool, or the API alone in scale-out mode), :class:`CeleryWorkerProcess` runs
``celery -A toothseg_worker worker``.  :func:`make_threshold_model` writes a small but genuine ONNX
model obeying the ToothSeg model contract (input ``image``, output ``logits``) for installs
where no trained model is shipped yet.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def make_threshold_model(path: Path, height: int = 64, width: int = 256, gain: float = 4.0) -> Path:
    """A tiny ONNX "segmenter": tooth logit = gain * (image - 0.25), gum logit = its negative.

    The geometry image is contrast-normalised mean curvature, so convex (tooth) regions
    come out as tooth.  Not accurate — but a real model file through the real runtime.
    """
    import onnx
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 1, height, width])
    y = helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["N", 2, height, width])
    nodes = [
        helper.make_node("Sub", ["image", "bias"], ["centered"]),
        helper.make_node("Mul", ["centered", "gain"], ["tooth"]),
        helper.make_node("Neg", ["tooth"], ["gum"]),
        helper.make_node("Concat", ["gum", "tooth"], ["logits"], axis=1),
    ]
    inits = [
        helper.make_tensor("bias", TensorProto.FLOAT, [], [0.25]),
        helper.make_tensor("gain", TensorProto.FLOAT, [], [gain]),
    ]
    graph = helper.make_graph(nodes, "threshold", [x], [y], initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    meta = {
        "producer": "toothseg",
        "model_format": "toothseg-unet-v1",
        "outputs": "background,tooth",
        "input_height": str(height),
        "input_width": str(width),
        "name": "threshold-test",
    }
    for k, v in meta.items():
        e = model.metadata_props.add()
        e.key, e.value = k, v
    onnx.checker.check_model(model)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(path))
    return path


def write_scan(path: Path, n_faces: int = 12000, seed: int = 0, jaw: str = "lower") -> Path:
    """A synthetic jaw scan as binary PLY (vertex order preserved)."""
    import trimesh

    from toothseg.eval.synthetic import make_jaw

    sj = make_jaw(jaw=jaw, n_faces=n_faces, seed=seed)
    mesh = trimesh.Trimesh(sj.mesh.vertices, sj.mesh.faces, process=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = mesh.export(file_type="ply")
    path.write_bytes(data if isinstance(data, bytes) else str(data).encode())
    return path


def base_env(extra: dict[str, Any]) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("TOOTHSEG_")}
    env.update(
        {
            "OMP_NUM_THREADS": "1",
            "OPENBLAS_NUM_THREADS": "1",
            "MKL_NUM_THREADS": "1",
            "PYTHONUNBUFFERED": "1",
            "TOOTHSEG_ONNX_THREADS": "1",
        }
    )
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.update({k: str(v) for k, v in extra.items()})
    return env


class _Proc:
    log_path: Path
    proc: subprocess.Popen[bytes] | None = None

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-8000:]
        except OSError:
            return ""

    def kill(self, sig: int = signal.SIGKILL) -> None:
        """Signal the whole process group (the server and its worker children)."""
        if self.proc is not None and self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)

    def stop(self) -> None:
        self.kill(signal.SIGTERM)


class ServerProcess(_Proc):
    """``python -m toothseg.serve`` on 127.0.0.1 and a free port, with the given env."""

    def __init__(self, env: dict[str, Any], log_path: Path, port: int | None = None) -> None:
        self.port = port or free_port()
        self.env = base_env({"TOOTHSEG_HOST": "127.0.0.1", "TOOTHSEG_PORT": self.port, **env})
        self.log_path = log_path
        self.url = f"http://127.0.0.1:{self.port}"

    def start(self, wait_ready: bool = True, timeout_s: float = 90.0) -> ServerProcess:
        fh = open(self.log_path, "ab")  # noqa: SIM115 - handed to the child
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "toothseg.serve"],
            env=self.env,
            stdout=fh,
            stderr=subprocess.STDOUT,
            cwd=ROOT,
            start_new_session=True,
        )
        fh.close()
        self.wait(path="/readyz" if wait_ready else "/livez", timeout_s=timeout_s)
        return self

    def wait(self, path: str = "/readyz", timeout_s: float = 90.0) -> None:
        deadline = time.monotonic() + timeout_s
        last = ""
        while time.monotonic() < deadline:
            if self.proc is not None and self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log()}")
            try:
                r = httpx.get(self.url + path, timeout=2.0)
                if r.status_code == 200:
                    return
                last = r.text
            except httpx.HTTPError as exc:
                last = repr(exc)
            time.sleep(0.2)
        raise RuntimeError(f"server not ready at {path} after {timeout_s}s: {last}\n{self.log()}")

    def __enter__(self) -> ServerProcess:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()


class CeleryWorkerProcess(_Proc):
    """``celery -A toothseg_worker worker`` with the given env (solo pool unless told otherwise)."""

    def __init__(self, env: dict[str, Any], log_path: Path, name: str, pool: str = "solo") -> None:
        self.env = base_env(env)
        self.log_path = log_path
        self.name = name
        self.pool = pool

    def start(self) -> CeleryWorkerProcess:
        fh = open(self.log_path, "ab")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "celery",
                "-A",
                "toothseg_worker",
                "worker",
                "--loglevel=INFO",
                f"--pool={self.pool}",
                "--concurrency=1",
                "-n",
                f"{self.name}@%h",
                "--without-gossip",
                "--without-mingle",
                "-Q",
                "toothseg",
            ],
            env=self.env,
            stdout=fh,
            stderr=subprocess.STDOUT,
            cwd=ROOT,
            start_new_session=True,
        )
        fh.close()
        return self


def upload(
    client: httpx.Client,
    path: Path,
    *,
    jaw: str | None = None,
    formats: str | None = None,
    callback_url: str | None = None,
    headers: dict[str, str] | None = None,
    filename: str | None = None,
) -> httpx.Response:
    data = {
        k: v
        for k, v in {"jaw": jaw, "formats": formats, "callback_url": callback_url}.items()
        if v is not None
    }
    with open(path, "rb") as fh:
        return client.post(
            "/v1/jobs",
            files={"file": (filename or path.name, fh, "application/octet-stream")},
            data=data,
            headers=headers or {},
        )


def poll(
    client: httpx.Client,
    job_id: str,
    until: tuple[str, ...] = ("succeeded", "failed", "canceled"),
    timeout_s: float = 60.0,
    interval_s: float = 0.1,
) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    job: dict[str, Any] = {}
    while time.monotonic() < deadline:
        r = client.get(f"/v1/jobs/{job_id}")
        r.raise_for_status()
        job = r.json()
        if job["state"] in until:
            return job
        time.sleep(interval_s)
    raise TimeoutError(f"job {job_id} still {job.get('state')} after {timeout_s}s: {job}")


def model_for_tests(tmp_dir: Path) -> Path:
    """The shipped model when this install has one, else a tiny threshold model in ``tmp_dir``."""
    try:
        from toothseg.auto.inference import default_model_path

        shipped = default_model_path()
    except ImportError:
        shipped = None
    if shipped is not None:
        return Path(shipped)
    return make_threshold_model(tmp_dir / "threshold.onnx")


class CallbackSink:
    """A loopback HTTP server recording POSTs; answers ``script``'s statuses in turn, then 200."""

    def __init__(self, script: list[int] | None = None) -> None:
        import http.server
        import threading

        self.requests: list[dict[str, Any]] = []
        self.script = list(script or [])
        sink = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802 - http.server API
                n = int(self.headers.get("content-length", "0"))
                body = self.rfile.read(n)
                sink.requests.append(
                    {
                        "path": self.path,
                        "headers": {k.lower(): v for k, v in self.headers.items()},
                        "body": body,
                    }
                )
                status = sink.script.pop(0) if sink.script else 200
                self.send_response(status)
                self.send_header("content-length", "0")
                self.end_headers()

            def log_message(self, *args: Any) -> None:
                pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.port = int(self.server.server_address[1])
        self.url = f"http://127.0.0.1:{self.port}/hook"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


def fuzz_seeds() -> dict[str, bytes]:
    """Seed corpus of the mesh-parser fuzzers: one small open mesh in every format and encoding
    (STL binary and ASCII, PLY binary and ASCII, OBJ, OFF, GLB, VTP ASCII and binary), plus
    polygon (quad) variants of the formats that have polygons.  Keys are
    ``<format>-<variant>``; the format is the part before the dash."""
    import numpy as np
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=1, radius=20.0)
    keep = sphere.vertices[sphere.faces].mean(axis=1)[:, 2] > -5.0  # open it: a cap, like a scan
    mesh = trimesh.Trimesh(sphere.vertices, sphere.faces[keep], process=False)

    def text(x: Any) -> bytes:
        return x if isinstance(x, bytes) else str(x).encode()

    seeds = {
        "stl-binary": text(mesh.export(file_type="stl")),
        "stl-ascii": text(mesh.export(file_type="stl_ascii")),
        "ply-binary": text(trimesh.exchange.ply.export_ply(mesh, encoding="binary")),
        "ply-ascii": text(trimesh.exchange.ply.export_ply(mesh, encoding="ascii")),
        "obj-tri": text(mesh.export(file_type="obj")),
        "off-tri": text(mesh.export(file_type="off")),
        "glb-tri": text(mesh.export(file_type="glb")),
    }
    grid = np.array([[x, y, 0.0] for y in range(4) for x in range(4)])
    quads = [
        [y * 4 + x, y * 4 + x + 1, (y + 1) * 4 + x + 1, (y + 1) * 4 + x]
        for y in range(3)
        for x in range(3)
    ]
    seeds["obj-quad"] = (
        "".join(f"v {a:g} {b:g} {c:g}\n" for a, b, c in grid)
        + "".join("f " + " ".join(str(i + 1) for i in q) + "\n" for q in quads)
    ).encode()
    seeds["off-quad"] = (
        f"OFF\n{len(grid)} {len(quads)} 0\n"
        + "".join(f"{a:g} {b:g} {c:g}\n" for a, b, c in grid)
        + "".join("4 " + " ".join(map(str, q)) + "\n" for q in quads)
    ).encode()
    head = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {len(grid)}\nproperty "
        "float x\nproperty float y\n"
        f"property float z\nelement face {len(quads)}\nproperty list uchar int "
        "vertex_indices\nend_header\n"
    )
    seeds["ply-quad"] = (
        head.encode()
        + grid.astype("<f4").tobytes()
        + b"".join(bytes([4]) + np.asarray(q, "<i4").tobytes() for q in quads)
    )
    seeds["vtp-ascii"] = vtp_bytes(mesh.vertices, mesh.faces, binary=False)
    seeds["vtp-binary"] = vtp_bytes(mesh.vertices, mesh.faces, binary=True)
    return seeds


def volume_fuzz_seeds() -> dict[str, bytes]:
    """Small CT volumes (8x8x3 voxels, anisotropic, oblique) in every reader's format; the
    ``dicomdir-slice`` seed is one slice of a 3-slice series (the others are written beside
    it unmutated)."""
    import io
    import json
    import tempfile
    import zipfile

    import nrrd
    import numpy as np

    from toothseg.io.volume import Volume, write_dicom_series, write_nifti, write_nrrd

    rng = np.random.default_rng(0)
    data = rng.normal(0, 80, (8, 8, 3)).round().astype(np.float32)
    data[2:6, 2:6, 1:3] += 2400.0  # a tooth-dense block
    c, s = np.cos(0.2), np.sin(0.2)
    aff = np.array([[0.3 * c, -0.3 * s, 0, 10.0], [0.3 * s, 0.3 * c, 0, -4.0], [0, 0, 0.5, 2.0]])
    vol = Volume(data, np.vstack([aff, [0, 0, 0, 1]]), "array")
    out: dict[str, bytes] = {}
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        write_nifti(vol, t / "v.nii")
        out["nifti-int16"] = (t / "v.nii").read_bytes()
        write_nifti(Volume(data + 0.5, vol.affine), t / "f.nii")
        out["nifti-float"] = (t / "f.nii").read_bytes()
        write_nifti(vol, t / "v.nii.gz")
        out["niftigz-int16"] = (t / "v.nii.gz").read_bytes()
        write_nrrd(vol, t / "v.nrrd")  # pynrrd's default: gzip encoding
        out["nrrd-gzip"] = (t / "v.nrrd").read_bytes()
        header: dict[str, Any] = {"space": "right-anterior-superior", "encoding": "raw"}
        header["space directions"] = vol.affine[:3, :3].T
        header["space origin"] = vol.affine[:3, 3]
        nrrd.write(str(t / "r.nrrd"), data.astype(np.int16), header)
        out["nrrd-raw"] = (t / "r.nrrd").read_bytes()
        files = write_dicom_series(vol, t / "dcm")
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
            for f in files:
                zf.write(f, f"series/{f.name}")
        out["dicomzip-stored"] = buf.getvalue()
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
            for f in files:
                zf.write(f, f.name)
        out["dicomzip-deflated"] = buf.getvalue()
        out["dicomdir-slice"] = files[1].read_bytes()
        out["_dicomdir-others"] = json.dumps(
            {f.name: f.read_bytes().hex() for i, f in enumerate(files) if i != 1}
        ).encode()
    return out


def vtp_bytes(vertices: Any, faces: Any, binary: bool = False) -> bytes:
    """A VTK XML PolyData file of a triangle mesh: ``ascii`` arrays, or inline ``binary``
    (base64 with a UInt32 byte-count header, VTK's default inline encoding)."""
    import base64

    import numpy as np

    v = np.asarray(vertices, np.float32)
    f = np.asarray(faces, np.int32)
    offsets = np.arange(1, len(f) + 1, dtype=np.int32) * 3

    def array(kind: str, name: str, comps: str, values: Any) -> str:
        if binary:
            raw = np.ascontiguousarray(values).tobytes()
            body = base64.b64encode(np.uint32(len(raw)).tobytes() + raw).decode()
            fmt = "binary"
        else:
            body = " ".join(f"{x:g}" if kind == "Float32" else str(int(x)) for x in values.ravel())
            fmt = "ascii"
        return f'<DataArray type="{kind}" {name}{comps}format="{fmt}">{body}</DataArray>'

    return "\n".join(
        [
            '<?xml version="1.0"?>',
            '<VTKFile type="PolyData" version="0.1" byte_order="LittleEndian" '
            'header_type="UInt32">',
            "<PolyData>",
            f'<Piece NumberOfPoints="{len(v)}" NumberOfPolys="{len(f)}">',
            "<Points>" + array("Float32", "", 'NumberOfComponents="3" ', v) + "</Points>",
            "<Polys>"
            + array("Int32", 'Name="connectivity" ', "", f)
            + array("Int32", 'Name="offsets" ', "", offsets)
            + "</Polys>",
            "</Piece></PolyData></VTKFile>",
        ]
    ).encode()


def _proc_stat(pid: int) -> list[str]:
    """Fields of ``/proc/PID/stat`` after the parenthesised command name (Linux)."""
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()


def nice_of(pid: int) -> int:
    """Nice value of a process (field 19 of ``/proc/PID/stat``)."""
    return int(_proc_stat(pid)[16])


def children_of(pid: int) -> list[int]:
    """Pids of the live direct children of ``pid``."""
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(_proc_stat(int(stat.parent.name))[1])
        except (OSError, ValueError, IndexError):
            continue  # gone meanwhile
        if ppid == pid:
            kids.append(int(stat.parent.name))
    return kids
