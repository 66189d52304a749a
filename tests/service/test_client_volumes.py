"""``toothseg.client`` with CT volumes against the live embedded server (real uvicorn, real
worker, real pipelines): ``submit_ct`` and ``submit_reconstruction`` (an optical upload, a
segmentation job's id, landmarks), sync and async, their result fetchers and errors."""

from __future__ import annotations

import asyncio
import io
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from recon_pairs import write_pair_files

from toothseg.client import AsyncClient, Client, ServiceError
from toothseg_service.testing import ServerProcess, model_for_tests


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    return write_pair_files(tmp_path_factory.mktemp("clientvol"))


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory):
    d = tmp_path_factory.mktemp("clientvolsrv")
    srv = ServerProcess(
        {
            "TOOTHSEG_DATA_DIR": d / "data",
            "TOOTHSEG_MODEL_PATH": model_for_tests(d),
            "TOOTHSEG_WORKERS": 1,
        },
        d / "server.log",
    )
    srv.start()
    yield srv
    srv.stop()


def _nodes(glb: bytes) -> list[str]:
    scene = trimesh.load(io.BytesIO(glb), file_type="glb", process=False)
    return sorted(scene.graph.nodes_geometry)


def test_submit_ct_and_its_results(server: ServerProcess, files: dict[str, Any]) -> None:
    with Client(server.url) as ts:
        job = ts.submit_ct(files["ct"], jaw="upper", threshold_hu=1400, wait_s=30)
        assert job.kind == "ct" and job.raw["threshold_hu"] == 1400.0 and job.raw["jaw"] == "upper"
        job = ts.wait(job.id, timeout_s=120, job=job)
        assert job.state == "succeeded", job.error
        fdi = job.result["fdi"] if job.result else []
        assert len(fdi) == 3
        doc = ts.result(job.id)
        assert doc["frame"] == "RAS" and [t["fdi"] for t in doc["teeth"]] == fdi
        assert doc["threshold_hu"] == 1400.0
        assert _nodes(ts.result_glb(job.id)) == [f"tooth_{n:02d}" for n in fdi]
        # bytes need a file name; a folder is not a volume
        with pytest.raises(ValueError, match="filename"):
            ts.submit_ct(files["ct"].read_bytes())
        with pytest.raises(ValueError, match="zip"):
            ts.submit_ct(files["ct"].parent)
        job = ts.submit_ct(files["ct"].read_bytes(), filename="x.nii.gz", formats="json")
        assert job.raw["formats"] == ["json"] and job.raw["input"]["filename"] == "x.nii.gz"
        with pytest.raises(ServiceError) as err:
            ts.submit_ct(b"not a volume" * 40, filename="x.nii")
        assert err.value.status == 422 and err.value.code == "volume-format"
        ts.wait(job.id, timeout_s=120)


def test_submit_reconstruction_sync(server: ServerProcess, files: dict[str, Any]) -> None:
    pair = files["pair"]
    with Client(server.url) as ts:
        with pytest.raises(ValueError, match="exactly one"):
            ts.submit_reconstruction(files["ct"])
        with pytest.raises(ValueError, match="exactly one"):
            ts.submit_reconstruction(files["ct"], optical=files["scan"], segmentation_job="x")
        with pytest.raises(ServiceError) as err:  # the server checks the landmarks
            ts.submit_reconstruction(
                files["ct"], optical=files["scan"], landmarks={"pairs": [[[0, 0, 0], [1, 1, 1]]]}
            )
        assert err.value.status == 422 and err.value.code == "validation-error"
        assert "at least 3 pairs" in err.value.detail
        job = ts.submit_reconstruction(
            files["ct"], optical=files["scan"].read_bytes(), optical_filename="s.ply", wait_s=60
        )
        assert job.kind == "reconstruction"
        job = ts.wait(job.id, timeout_s=180, job=job)
        assert job.state == "succeeded", job.error
        fdi = job.result["fdi"] if job.result else []
        doc = ts.result(job.id)
        assert np.array(doc["registration"]["matrix"]).shape == (4, 4)
        assert abs(doc["registration"]["scale"] - pair.scale) < 0.01
        assert [t["fdi"] for t in doc["teeth"]] == fdi and len(fdi) == 3
        want = sorted([f"tooth_{n:02d}" for n in fdi] + ["gum", "bone"])
        assert _nodes(ts.result_glb(job.id)) == want
        with zipfile.ZipFile(io.BytesIO(ts.result_stl_zip(job.id))) as z:
            assert sorted(z.namelist()) == [f"tooth_{n:02d}.stl" for n in fdi]
        assert json.loads(ts.result_bytes(job.id, "json")) == doc
        # a job that fails: the problem is on the job
        bad = ts.wait(ts.submit_reconstruction(files["empty"], optical=files["scan"]).id)
        assert bad.state == "failed" and bad.error is not None
        assert bad.error["type"].endswith("/no-teeth")
        with pytest.raises(ServiceError) as err:
            ts.result_stl_zip(bad.id)
        assert err.value.status == 409 and err.value.code == "job-has-no-result"
        assert ts.cancel(bad.id) is None  # a finished job is deleted
        with pytest.raises(ServiceError) as err:
            ts.job(bad.id)
        assert err.value.status == 404


def test_submit_reconstruction_async_from_a_segmentation_job(
    server: ServerProcess, files: dict[str, Any]
) -> None:
    pair = files["pair"]
    idx = np.random.default_rng(1).choice(len(pair.vertices), 3, replace=False)
    optical = pair.vertices[idx]
    ct = (optical - pair.matrix[:3, 3]) @ np.linalg.inv(pair.matrix[:3, :3]).T

    async def run() -> tuple[Any, dict[str, Any], bytes]:
        async with AsyncClient(server.url) as ts:
            seg = await ts.wait((await ts.submit(files["scan"], wait_s=30)).id, timeout_s=120)
            assert seg.state == "succeeded", seg.error
            with pytest.raises(ServiceError) as err:
                await ts.submit_reconstruction(files["ct"], segmentation_job="0" * 24)
            assert err.value.status == 404 and err.value.code == "job-not-found"
            job = await ts.submit_reconstruction(
                files["ct"].read_bytes(),
                filename="ct.nii.gz",
                segmentation_job=seg.id,
                jaw="upper",
                landmarks=(ct, optical),
                formats=("json", "stl-zip"),
            )
            assert job.raw["landmarks"] == [
                {"ct": list(c), "optical": list(o)}
                for c, o in zip(ct.tolist(), optical.tolist(), strict=True)
            ]
            job = await ts.wait(job.id, timeout_s=180)
            return job, await ts.result(job.id), await ts.result_stl_zip(job.id)

    job, doc, stl_zip = asyncio.run(run())
    assert job.state == "succeeded", job.error
    assert job.raw["optical"]["segmentation_job"] is not None and job.raw["jaw"] == "upper"
    assert doc["registration"]["method"].startswith("landmarks")
    assert abs(doc["registration"]["scale"] - pair.scale) < 0.01
    with zipfile.ZipFile(io.BytesIO(stl_zip)) as z:
        assert sorted(z.namelist()) == [f"tooth_{t['fdi']:02d}.stl" for t in doc["teeth"]]
    assert job.result is not None and sorted(job.result["files"]) == ["json", "stl-zip"]


def test_landmarks_from_a_json_file(tmp_path: Path) -> None:
    """The landmark forms the client sends as the field (JSON text; the server parses it)."""
    from toothseg.client.transport import _landmarks_json
    from toothseg.ct.complete import load_landmarks, parse_landmarks

    pairs = {"pairs": [{"ct": [i, 0.0, 1.0], "optical": [0.0, i, 2.0]} for i in range(3)]}
    f = tmp_path / "pairs.json"
    f.write_text(json.dumps(pairs))
    arrays = load_landmarks(f)
    for given in (pairs, pairs["pairs"], json.dumps(pairs), f, arrays):
        ct, opt = parse_landmarks(json.loads(_landmarks_json(given)))
        assert np.array_equal(ct, arrays[0]) and np.array_equal(opt, arrays[1]), given
