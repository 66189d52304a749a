"""Inference speed of the shipped (or a given) ONNX U-Net on 2 CPU threads.

Times (a) the raw onnxruntime call on one 256×1024 geometry image and (b) the full
``OnnxSegmenter.predict`` (resize, run, decode with the core-seeded watershed,
island removal), median of ``--repeat`` runs after one warm-up.  Uses a cached
geometry image from ``~/.cache/toothseg/dataset`` when one exists, else a
synthetic jaw through :func:`toothseg.auto.pipeline.prepare_scan`.

Run::

    .venv/bin/python benchmarks/bench_inference.py [--model models/toothseg_unet.onnx] \
        [--threads 2] [--repeat 20] [--out benchmarks/results/training_inference.md]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np


def _image() -> tuple[np.ndarray, str]:
    from toothseg.training.dataset import default_cache_dir

    files = sorted(default_cache_dir().glob("0*.npz"))
    if files:
        with np.load(files[0]) as z:
            return z["image"].astype(np.float32), f"cached real scan {files[0].name.split('-')[0]}"
    from toothseg.auto.pipeline import prepare_scan
    from toothseg.eval.synthetic import make_jaw

    prep = prepare_scan(make_jaw("lower", n_faces=16000, seed=0).mesh)
    return np.asarray(prep.gimage.image, np.float32), "synthetic lower jaw (16k faces)"


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _time_predict(seg, img: np.ndarray, repeat: int) -> tuple[list[float], np.ndarray]:
    seg.predict(img)
    full = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        inst = seg.predict(img)
        full.append((time.perf_counter() - t0) * 1e3)
    return full, inst


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--model", default=None, help="ONNX file (default: the shipped model)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeat", type=int, default=20)
    p.add_argument("--out", default=None, help="append a markdown table here")
    a = p.parse_args(argv)
    import onnxruntime as ort

    from toothseg.auto.inference import OnnxSegmenter, default_model_path

    path = Path(a.model) if a.model else default_model_path()
    if path is None:
        raise SystemExit("no model: pass --model PATH")
    seg = OnnxSegmenter(path, threads=a.threads)
    img, src = _image()
    x = img[None, None]
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = a.threads
    opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
    sess.run(["logits"], {"image": x})
    raw = []
    for _ in range(a.repeat):
        t0 = time.perf_counter()
        sess.run(["logits"], {"image": x})
        raw.append((time.perf_counter() - t0) * 1e3)
    full, inst = _time_predict(seg, img, a.repeat)
    tta, inst_tta = _time_predict(
        OnnxSegmenter(path, threads=a.threads, flip_tta=True), img, a.repeat
    )
    size_mb = path.stat().st_size / 1e6
    rows = [
        f"| {path.name} | {size_mb:.2f} | {seg.metadata.get('outputs')} | {a.threads} | "
        f"{statistics.median(raw):.1f} | {min(raw):.1f} | {statistics.median(full):.1f} | "
        f"{statistics.median(tta):.1f} | {int(inst.max())} / {int(inst_tta.max())} |"
    ]
    head = (
        f"\n## {time.strftime('%Y-%m-%d %H:%M')} on {_cpu_name()}, "
        f"{os.cpu_count()} CPUs visible (shared machine), input: {src}\n\n"
        "| model | MB | outputs | threads | onnxruntime median ms | min ms | predict() median ms "
        "| predict() with flip TTA median ms | teeth (plain / TTA) |\n"
        "|---|---|---|---|---|---|---|---|---|"
    )
    text = head + "\n" + "\n".join(rows) + "\n"
    print(text)
    if a.out:
        with open(a.out, "a") as fh:
            fh.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
