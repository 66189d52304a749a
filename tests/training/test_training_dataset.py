"""Dataset builder, targets, folds, pixel metrics and the resumable training loop."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy import ndimage

from toothseg.errors import DatasetError
from toothseg.training.dataset import (
    build_cache,
    cache_scan,
    list_scans,
    read_labels,
    validate_folder,
)
from toothseg.training.dataset_targets import Arrays, TargetConfig, make_targets, pixel_fdi
from toothseg.training.pixel_metrics import instance_scores, pixel_accuracy


@pytest.fixture(scope="module")
def jaw():
    from toothseg.eval.synthetic import make_jaw

    return make_jaw(jaw="lower", n_faces=12000, missing=(36,), seed=3)


def _write_scan(folder: Path, name: str, sj, **override) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(sj.mesh.vertices, sj.mesh.faces, process=False).export(folder / f"{name}.ply")
    doc = {
        "id_patient": name.split("_")[0],
        "jaw": sj.jaw,
        "labels": np.asarray(sj.labels).tolist(),
        "instances": np.asarray(sj.instances).tolist(),
        "face_labels": np.asarray(sj.face_labels).tolist(),
    }
    doc.update(override)
    (folder / f"{name}.json").write_text(json.dumps(doc))


# ------------------------------------------------------------------ folder validation
def test_missing_label_file_names_the_scan(tmp_path, jaw) -> None:
    _write_scan(tmp_path, "001_L", jaw)
    (tmp_path / "001_L.json").rename(tmp_path / "002_L.json")
    with pytest.raises(DatasetError, match=r"001_L\.ply: no label file"):
        list_scans(tmp_path)


def test_label_file_without_scan(tmp_path, jaw) -> None:
    _write_scan(tmp_path, "001_L", jaw)
    (tmp_path / "003_U.json").write_text("{}")
    with pytest.raises(DatasetError, match=r"003_U\.json: label file without a scan"):
        list_scans(tmp_path)


def test_wrong_label_length_names_the_file(tmp_path, jaw) -> None:
    _write_scan(tmp_path, "001_L", jaw, face_labels=np.asarray(jaw.face_labels)[:-5].tolist())
    with pytest.raises(
        DatasetError, match=r"001_L\.json.*'face_labels' has \d+ entries but the scan has \d+ faces"
    ):
        validate_folder(tmp_path)


def test_unknown_fdi_code_names_the_file(tmp_path, jaw) -> None:
    fl = np.asarray(jaw.face_labels).copy()
    fl[:3] = 19
    _write_scan(tmp_path, "001_L", jaw, face_labels=fl.tolist())
    with pytest.raises(
        DatasetError, match=r"001_L\.json: unknown FDI codes in 'face_labels': \[19\]"
    ):
        validate_folder(tmp_path)


def test_wrong_jaw_codes_and_bad_json(tmp_path, jaw) -> None:
    _write_scan(tmp_path, "001_L", jaw, jaw="upper")
    with pytest.raises(DatasetError, match="jaw is 'upper' but labels contain"):
        validate_folder(tmp_path)
    (tmp_path / "001_L.json").write_text("{not json")
    with pytest.raises(DatasetError, match=r"001_L\.json: cannot read label JSON"):
        read_labels(tmp_path / "001_L.json", 10, 10)


def test_empty_or_missing_folder(tmp_path) -> None:
    with pytest.raises(DatasetError, match="does not exist"):
        list_scans(tmp_path / "nope")
    with pytest.raises(DatasetError, match="no scans"):
        list_scans(tmp_path)


# ------------------------------------------------------------------ targets
def _touching_labels() -> np.ndarray:
    fdi = np.zeros((40, 120), np.int16)
    fdi[10:30, 10:60] = 31
    fdi[10:30, 60:110] = 32  # shares a long edge with tooth 31
    fdi[0, :] = -1  # empty row
    fdi[20, 100] = -2  # a hole-fill pixel
    return fdi


def test_shrunk_teeth_never_touch_and_keep_inside() -> None:
    fdi = _touching_labels()
    cfg = TargetConfig(erode_px=1.0, gap_px=2.0, band_px=1.0)
    t = make_targets(fdi, cfg)
    inst = t["instances"]
    assert set(np.unique(inst).tolist()) == {0, 31, 32}
    assert np.all((inst == 0) | (inst == fdi))  # shrunk masks lie inside the truth
    # distance between the two shrunk teeth >= 2 * gap
    d = ndimage.distance_transform_edt(inst != 31)
    assert d[inst == 32].min() > 2 * cfg.gap_px
    # the gap between them is weighted rho, the far gum 1, the hole-fill pixel 0
    assert t["weight"][20, 60] == cfg.rho and t["weight"][35, 5] == 1.0
    assert t["weight"][20, 100] == 0.0
    # cores are inside their teeth and far from the border
    assert np.all(t["core"] <= t["tooth"])
    assert t["core"][20, 35] == 1 and t["core"][11, 35] == 0


def test_pixel_fdi_through_face_map() -> None:
    pix2face = np.array([[-1, 0, 1], [2, 2, 0]])
    face_map = np.array([5, -1, 0])  # work face 1 is a hole-fill face
    face_labels = np.array([11, 0, 0, 0, 0, 21], np.int32)
    out = pixel_fdi(pix2face, face_map, face_labels)
    assert out.tolist() == [[-1, 21, -2], [11, 11, 21]]


# ------------------------------------------------------------------ through prepare_scan
def test_build_cache_through_prepare_scan(tmp_path, jaw) -> None:
    pytest.importorskip("toothseg.auto.geometry_image")
    _write_scan(tmp_path / "data", "001_L", jaw)
    cdir = tmp_path / "cache"
    (path,) = build_cache(tmp_path / "data", cdir)
    with np.load(path) as z:
        assert z["image"].shape == (256, 1024) and z["image"].dtype == np.float32
        teeth = set(np.unique(z["instances"]).tolist()) - {0}
        present = set(np.unique(jaw.face_labels).tolist()) - {0}
        assert teeth <= present and len(teeth) >= len(present) - 1
        assert 36 not in teeth
        frac = float((z["weight"] > 1).mean())
        assert 0.01 < frac < 0.15  # paper 000: boundary ~5 % of the pixels
        inst = z["instances"]
        for t in teeth:  # no shrunk tooth touches another
            grown = ndimage.binary_dilation(inst == t, iterations=2)
            assert not np.any(grown & (inst > 0) & (inst != t))
        assert str(z["patient"]) == "001" and str(z["jaw"]) == "lower"
    mtime = path.stat().st_mtime_ns
    rec = list_scans(tmp_path / "data")[0]
    assert cache_scan(rec, cdir) == path and path.stat().st_mtime_ns == mtime  # reused


def test_variant_cache_goes_through_the_proxy_and_keeps_the_patient(tmp_path, jaw) -> None:
    from toothseg.training.dataset_variants import build_variant_cache

    _write_scan(tmp_path / "data", "007_L", jaw)
    cdir = tmp_path / "cache"
    (path,) = build_variant_cache(tmp_path / "data", cdir, per_scan=1, seed=0)
    assert "~" in path.name  # NAME~METHODnk-sigma
    with np.load(path) as z:
        assert str(z["patient"]) == "007" and str(z["jaw"]) == "lower"
        assert z["image"].shape == (256, 1024)
        teeth = set(np.unique(z["instances"]).tolist()) - {0}
        present = set(np.unique(jaw.face_labels).tolist()) - {0}
        # the labels followed subdivision, noise and decimation: the same teeth, 36 missing
        assert teeth <= present and len(teeth) >= len(present) - 1 and 36 not in teeth
    mtime = path.stat().st_mtime_ns
    assert build_variant_cache(tmp_path / "data", cdir, per_scan=1, seed=0) == [path]
    assert path.stat().st_mtime_ns == mtime  # reused


# ------------------------------------------------------------------ folds & metrics
def test_patient_folds_keep_jaws_together() -> None:
    from toothseg.training.cv import patient_folds

    pats = [f"{i:03d}" for i in range(30) for _ in ("U", "L")]
    folds = patient_folds(pats, 5, seed=1)
    for i in range(0, 60, 2):
        assert folds[i] == folds[i + 1]
    assert np.bincount(folds).tolist() == [12] * 5
    with pytest.raises(ValueError, match="cannot make"):
        patient_folds(["a", "b"], 5)


def test_cv_schedule_in_minutes_or_epochs() -> None:
    from toothseg.training.cv import build_parser

    p = build_parser()
    a = p.parse_args(["data", "--epochs", "39.3"])
    assert a.epochs == 39.3 and a.minutes is None
    assert p.parse_args(["data", "--minutes", "12"]).minutes == 12.0
    with pytest.raises(SystemExit):
        p.parse_args(["data", "--minutes", "12", "--epochs", "3"])


def test_instance_scores_merged_split_found() -> None:
    truth = np.zeros((10, 40), int)
    truth[2:8, 2:10], truth[2:8, 12:20], truth[2:8, 22:30] = 11, 12, 13
    pred = np.zeros_like(truth)
    pred[2:8, 2:20] = 1  # teeth 11 and 12 merged
    pred[2:8, 22:26], pred[2:8, 26:30] = 2, 3  # tooth 13 split
    pred[0, 35:40] = 4  # spurious
    s = instance_scores(pred, truth)
    assert s == {"teeth": 3, "found": 0, "merged": 2, "split": 1, "spurious": 1}
    assert instance_scores(truth, truth)["found"] == 3
    # wrong pixels: the 6x2 gap between 11 and 12 filled by the merge + the 5 spurious ones
    assert pixel_accuracy(pred, truth) == pytest.approx(1 - 17 / 400)


# ------------------------------------------------------------------ training loop
def _fake_arrays(n: int, seed: int) -> Arrays:
    rng = np.random.default_rng(seed)
    h, w = 32, 128
    imgs, tg, ins = [], [], []
    for _ in range(n):
        fdi = np.zeros((h, w), np.int16)
        x = 4
        for t in range(5):
            wd = int(rng.integers(18, 24))
            fdi[8:24, x : x + wd] = 41 + t
            x += wd
        img = np.where(fdi > 0, 1.0, -1.0).astype(np.float32) + rng.normal(0, 0.1, (h, w)).astype(
            np.float32
        )
        tt = make_targets(fdi, TargetConfig())
        imgs.append(img[None])
        tg.append(np.stack([tt["tooth"], tt["core"], tt["weight"]]).astype(np.float32))
        ins.append(tt["instances"])
    return Arrays(
        np.stack(imgs),
        np.stack(tg),
        np.stack(ins),
        np.full(n, -1.0, np.float32),
        [str(i) for i in range(n)],
        [str(i) for i in range(n)],
    )


def test_training_learns_and_resumes(tmp_path) -> None:
    pytest.importorskip("torch")
    from toothseg.training.train import TrainConfig, train_arrays

    tr, va = _fake_arrays(8, 0), _fake_arrays(2, 1)
    ck = tmp_path / "ck.pt"
    cfg = TrainConfig(
        minutes=None,
        epochs=30,
        batch=4,
        base=4,
        depth=2,
        threads=1,
        lr=1e-2,
        checkpoint=str(ck),
        progress=False,
        bf16=False,
    )
    net, s = train_arrays(tr, va, cfg)
    assert s["steps"] == 60 and ck.exists()
    assert s["val"]["pixel_acc"] > 0.9
    # resuming a finished run does no more steps and returns the same weights
    net2, s2 = train_arrays(tr, None, cfg, resume=True)
    assert s2["steps"] == 60
    for a, b in zip(net.state_dict().values(), net2.state_dict().values(), strict=True):
        assert np.allclose(a.numpy(), b.numpy())
    # a longer schedule with other settings does not reuse the checkpoint
    cfg3 = TrainConfig(**{**cfg.__dict__, "epochs": 1})
    _, s3 = train_arrays(tr, None, cfg3, resume=True)
    assert s3["steps"] == 2


def test_cache_fingerprint_covers_every_pipeline_module() -> None:
    # the layout move once renamed every module behind the cache key and the key stopped
    # depending on the code; a module that is missing must fail loudly instead
    import importlib.util

    from toothseg.training.dataset import PIPELINE_MODULES, VARIANT_MODULES, pipeline_fingerprint

    for mod in PIPELINE_MODULES + VARIANT_MODULES:
        assert importlib.util.find_spec(f"toothseg.{mod}") is not None, mod
    full = pipeline_fingerprint()
    assert full != pipeline_fingerprint(PIPELINE_MODULES[:-1])
    assert pipeline_fingerprint(VARIANT_MODULES) != pipeline_fingerprint(VARIANT_MODULES[:1])
    with pytest.raises(ValueError, match="toothseg.pipeline"):
        pipeline_fingerprint(("pipeline",))
