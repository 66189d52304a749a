"""Train the tooth-identity classifier of :mod:`toothseg.auto.fdi_model` (CPU, minutes).

Per labelled scan the true teeth give descriptors in the arch frame
(:func:`toothseg.auto.fdi_model.tooth_descriptors`); augmented copies remove 1-3 random
teeth (the frame is recomputed without them), so the classifier sees gaps, missing
incisors and absent molars it would otherwise only meet at test time.  Lengths are
also jittered by a common scale factor in [0.9, 1.1] (small and large patients).
Every tooth gives two samples: its features on its own side (class = its position
1..8) and on the other side (class 0).

The classifier is a 2-hidden-layer MLP (16, 16, ReLU, weight decay 0.05) trained with AdamW and
cross entropy in torch, exported as numpy weights (``.npz``).

Usage::

    python -m toothseg.training.fdi_train DATA_DIR --cv 5 --out models/toothseg_fdi.npz
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from toothseg.auto.fdi_model import N_CLASS, ToothClassifier, context_features


def scan_record(vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, drop: list[int] | None = None) -> dict[str, Any]:
    """Descriptors and true (side, position) of the teeth of one labelled scan.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    labels : (n,) int
        True FDI per vertex.
    drop : list of int, optional
        FDI codes to remove first (set to gum).

    Returns
    -------
    dict with ``desc`` (t, N_DESC) float64, ``sigma`` (t,) int64, ``pos`` (t,) int64,
    ``codes`` (t,) int64, ``upper`` bool.
    """
    from toothseg.auto.fdi import occlusal_and_anterior
    from toothseg.auto.fdi_model import tooth_descriptors

    lab = np.asarray(labels, np.int64).copy()
    if drop:
        lab[np.isin(lab, drop)] = 0
    codes = np.unique(lab[lab > 0])
    upper = bool(codes.size and codes[0] // 10 in (1, 2))
    frame = occlusal_and_anterior(vertices, faces, lab)
    desc = tooth_descriptors(vertices, faces, lab, frame, codes)
    superior = -frame.occlusal if upper else frame.occlusal
    plus_x_is_right = float(np.cross(frame.anterior, superior) @ frame.ex) > 0
    right = (codes // 10) == (1 if upper else 4)
    sigma = np.where(right == plus_x_is_right, 1, -1)
    return {"desc": desc, "sigma": sigma, "pos": codes % 10, "codes": codes, "upper": upper}


def extract(data_dir: Path, n_aug: int = 6, seed: int = 0, log: Any = print) -> list[dict[str, Any]]:
    """Records of every scan (``aug == 0``) and ``n_aug`` augmented copies each."""
    from toothseg.training.dataset import list_scans, load_scan_mesh, read_labels

    rng = np.random.default_rng(seed)
    out = []
    for rec in list_scans(data_dir):
        mesh = load_scan_mesh(rec.mesh_path)
        v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
        lab = np.asarray(read_labels(rec.label_path, len(v), len(f))["labels"], np.int64)
        codes = np.unique(lab[lab > 0])
        r = scan_record(v, f, lab)
        out.append({**r, "name": rec.name, "patient": rec.patient, "aug": 0})
        for a in range(n_aug):
            k = int(rng.integers(1, 4))
            drop = rng.choice(codes, size=min(k, len(codes) - 4), replace=False).tolist()
            out.append({**scan_record(v, f, lab, drop), "name": rec.name, "patient": rec.patient, "aug": a + 1})
        log(f"{rec.name}: {len(codes)} teeth")
    return out


def samples(recs: list[dict[str, Any]], scales: tuple[float, ...] = (1.0,)) -> tuple[np.ndarray, np.ndarray]:
    """(features, classes) of every tooth on both sides, at every length scale."""
    xs, ys = [], []
    for r in recs:
        for sc in scales:
            d = r["desc"].copy()
            d[:, :7] *= sc  # every descriptor is a length in mm
            for sigma in (1, -1):
                xs.append(context_features(d, sigma, r["upper"]))
                ys.append(np.where(r["sigma"] == sigma, r["pos"], 0))
    return np.concatenate(xs), np.concatenate(ys).astype(np.int64)


def train_mlp(x: np.ndarray, y: np.ndarray, hidden: int = 16, epochs: int = 60, seed: int = 0,
              lr: float = 3e-3, wd: float = 0.05) -> ToothClassifier:
    """Full-batch-ish AdamW training of the MLP; returns numpy weights."""
    import torch

    torch.manual_seed(seed)
    mean = x.mean(0)
    std = np.where(x.std(0) > 1e-9, x.std(0), 1.0)
    xt = torch.tensor((x - mean) / std, dtype=torch.float32)
    yt = torch.tensor(y)
    net = torch.nn.Sequential(
        torch.nn.Linear(x.shape[1], hidden), torch.nn.ReLU(),
        torch.nn.Linear(hidden, hidden), torch.nn.ReLU(),
        torch.nn.Linear(hidden, N_CLASS),
    )
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=wd)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs)
    gen = torch.Generator().manual_seed(seed)
    bs = 1024
    for _ in range(epochs):
        perm = torch.randperm(len(xt), generator=gen)
        for k in range(0, len(xt), bs):
            idx = perm[k : k + bs]
            loss = torch.nn.functional.cross_entropy(net(xt[idx]), yt[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
        sched.step()
    lin = [m for m in net if isinstance(m, torch.nn.Linear)]
    return ToothClassifier(
        mean, std,
        [m.weight.detach().numpy().T.astype(np.float64) for m in lin],
        [m.bias.detach().numpy().astype(np.float64) for m in lin],
    )


def fit_temperature(logits_lp: list[np.ndarray], targets: list[np.ndarray]) -> float:
    """Temperature minimising the held-out NLL of the per-tooth class log-probs."""
    lp = np.concatenate(logits_lp)
    y = np.concatenate(targets)
    best, best_t = np.inf, 1.0
    for temp in np.arange(0.5, 3.01, 0.05):
        z = lp / temp
        z = z - z.max(1, keepdims=True)
        z = z - np.log(np.exp(z).sum(1, keepdims=True))
        nll = -z[np.arange(len(y)), y].mean()
        if nll < best:
            best, best_t = nll, float(temp)
    return best_t


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data")
    ap.add_argument("--out", default="models/toothseg_fdi.npz")
    ap.add_argument("--aug", type=int, default=6)
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--features", default=None, help="cache of the extracted records (.npy pickle-free npz)")
    args = ap.parse_args(argv)
    t0 = time.time()
    recs = extract(Path(args.data), args.aug, log=lambda s: print(s, file=sys.stderr, flush=True))
    x, y = samples(recs, (0.9, 1.0, 1.1))
    clf = train_mlp(x, y, epochs=args.epochs)
    clf.meta = {"scans": str(sum(r["aug"] == 0 for r in recs)), "aug": str(args.aug), "epochs": str(args.epochs),
                "seconds": f"{time.time() - t0:.0f}"}
    clf.save(args.out)
    print(f"wrote {args.out} ({len(x)} samples, {time.time() - t0:.0f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
