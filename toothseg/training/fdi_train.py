"""Train the tooth-identity classifier of :mod:`toothseg.auto.fdi_model` (CPU, minutes).

Per labelled scan the true teeth give descriptors in the arch frame
(:func:`toothseg.auto.fdi_model.tooth_descriptors`); augmented copies remove 1-3 random
teeth (the frame is recomputed without them), so the classifier sees gaps, missing
incisors and absent molars it would otherwise only meet at test time.  Lengths are
also jittered by a common scale factor in [0.9, 1.1] (small and large patients).
Every tooth gives two samples: its features on its own side (class = its position
1..8) and on the other side (class 0).

The shipped classifier is the structured model (:func:`train_chain`): a 2-hidden-layer MLP
(32, 32, ReLU) per tooth plus learned transitions between consecutive teeth, trained with
AdamW (weight decay 0.05) by the likelihood of the whole true numbering in torch, exported
as numpy weights (``.npz``).  :func:`train_mlp` trains the per-tooth MLP alone (16, 16,
cross entropy; the model before it).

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


def scan_record(
    vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, drop: list[int] | None = None
) -> dict[str, Any]:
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


def extract(
    data_dir: Path, n_aug: int = 6, seed: int = 0, log: Any = print
) -> list[dict[str, Any]]:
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
            out.append(
                {
                    **scan_record(v, f, lab, drop),
                    "name": rec.name,
                    "patient": rec.patient,
                    "aug": a + 1,
                }
            )
        log(f"{rec.name}: {len(codes)} teeth")
    return out


def samples(
    recs: list[dict[str, Any]], scales: tuple[float, ...] = (1.0,)
) -> tuple[np.ndarray, np.ndarray]:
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


def train_mlp(
    x: np.ndarray,
    y: np.ndarray,
    hidden: int = 16,
    epochs: int = 60,
    seed: int = 0,
    lr: float = 3e-3,
    wd: float = 0.05,
) -> ToothClassifier:
    """Full-batch-ish AdamW training of the MLP; returns numpy weights."""
    import torch

    torch.manual_seed(seed)
    mean = x.mean(0)
    std = np.where(x.std(0) > 1e-9, x.std(0), 1.0)
    xt = torch.tensor((x - mean) / std, dtype=torch.float32)
    yt = torch.tensor(y)
    net = torch.nn.Sequential(
        torch.nn.Linear(x.shape[1], hidden),
        torch.nn.ReLU(),
        torch.nn.Linear(hidden, hidden),
        torch.nn.ReLU(),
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
        mean,
        std,
        [m.weight.detach().numpy().T.astype(np.float64) for m in lin],
        [m.bias.detach().numpy().astype(np.float64) for m in lin],
    )


def chain_sequences(
    recs: list[dict[str, Any]], scales: tuple[float, ...] = (1.0,)
) -> dict[str, np.ndarray]:
    """Padded training sequences of the structured model: every record at every length scale.

    Parameters
    ----------
    recs : list of dict
        From :func:`scan_record` (``desc``, ``sigma``, ``pos``, ``upper``).
    scales : tuple of float
        Common length factors (every descriptor is a length in mm).

    Returns
    -------
    dict
        ``xp``, ``xm`` (B, T, F) float32 context features on side +1 / -1 (teeth in arch
        order); ``pf`` (B, T - 1, P) float32 features of consecutive pairs; ``y`` (B, T)
        int64 ordered labels; ``n`` (B,) int64 lengths; ``cp``, ``cm`` (B, T) int64 the
        9-class targets on each side (auxiliary per-tooth loss).  Records whose true
        labels are not increasing along the arch are left out (in the 120 scans: 036_L, whose
        annotated 38 is a fragment between 32 and 31).
    """
    from toothseg.auto.fdi_model import (
        FEATURE_NAMES,
        N_LABEL,
        PAIR_FEATURE_NAMES,
        pair_features,
        side_pos_label,
    )

    rows = []
    for r in recs:
        o = np.argsort(r["desc"][:, 0], kind="stable")
        y = np.array(
            [
                side_pos_label(int(sg), int(p))
                for sg, p in zip(r["sigma"][o], r["pos"][o], strict=True)
            ]
        )
        if len(y) > N_LABEL or (len(y) > 1 and np.any(np.diff(y) <= 0)):
            continue
        for sc in scales:
            d = r["desc"][o].copy()
            d[:, :7] *= sc
            pf = pair_features(d, r["upper"])
            idx = np.arange(len(d) - 1)
            rows.append(
                (
                    context_features(d, 1, r["upper"]),
                    context_features(d, -1, r["upper"]),
                    pf[idx, idx + 1],
                    y,
                    np.where(r["sigma"][o] == 1, r["pos"][o], 0),
                    np.where(r["sigma"][o] == -1, r["pos"][o], 0),
                )
            )
    b, t = len(rows), N_LABEL
    nf, npf = len(FEATURE_NAMES), len(PAIR_FEATURE_NAMES)
    out: dict[str, np.ndarray] = {
        "xp": np.zeros((b, t, nf), np.float32),
        "xm": np.zeros((b, t, nf), np.float32),
        "pf": np.zeros((b, t - 1, npf), np.float32),
        "y": np.zeros((b, t), np.int64),
        "n": np.zeros(b, np.int64),
        "cp": np.full((b, t), -100, np.int64),
        "cm": np.full((b, t), -100, np.int64),
    }
    for k, (xp, xm, pf, y, cp, cm) in enumerate(rows):
        n = len(y)
        out["xp"][k, :n], out["xm"][k, :n], out["y"][k, :n], out["n"][k] = xp, xm, y, n
        out["pf"][k, : n - 1], out["cp"][k, :n], out["cm"][k, :n] = pf, cp, cm
    return out


def train_chain(
    seqs: dict[str, np.ndarray],
    hidden: int = 32,
    pair_hidden: int = 8,
    epochs: int = 80,
    seed: int = 0,
    lr: float = 3e-3,
    wd: float = 0.05,
    aux: float = 0.3,
    batch: int = 256,
) -> ToothClassifier:
    """Train the structured model (per-tooth MLP + learned transitions) by the chain likelihood.

    The loss is the negative log-likelihood of the true labelling of each sequence under
    the linear-chain model of :func:`toothseg.auto.fdi_model.chain_potentials` (forward
    algorithm over the 16 ordered labels), plus ``aux`` times the per-tooth cross entropy
    of the 9-class heads.  The transition table and the start / end scores are tied to
    their mirror images (reversing the arch swaps the sides).

    Returns
    -------
    ToothClassifier
        With ``chain`` set; temperature 1.
    """
    import torch

    from toothseg.auto.fdi_model import N_LABEL, N_SKIP, ChainModel, skip_category

    torch.manual_seed(seed)
    n_of = seqs["n"]
    valid = np.arange(seqs["y"].shape[1])[None, :] < n_of[:, None]
    xs = np.concatenate([seqs["xp"][valid], seqs["xm"][valid]])
    mean = xs.mean(0).astype(np.float64)
    std = np.where(xs.std(0) > 1e-9, xs.std(0), 1.0).astype(np.float64)
    pv = np.arange(seqs["pf"].shape[1])[None, :] < (n_of - 1)[:, None]
    pfs = seqs["pf"][pv]
    pmean = pfs.mean(0).astype(np.float64)
    pstd = np.where(pfs.std(0) > 1e-9, pfs.std(0), 1.0).astype(np.float64)
    tt = {k: torch.tensor(v) for k, v in seqs.items()}
    tt["xp"] = (tt["xp"] - torch.tensor(mean, dtype=torch.float32)) / torch.tensor(
        std, dtype=torch.float32
    )
    tt["xm"] = (tt["xm"] - torch.tensor(mean, dtype=torch.float32)) / torch.tensor(
        std, dtype=torch.float32
    )
    tt["pf"] = (tt["pf"] - torch.tensor(pmean, dtype=torch.float32)) / torch.tensor(
        pstd, dtype=torch.float32
    )
    nf = xs.shape[1]
    net = torch.nn.Sequential(
        torch.nn.Linear(nf, hidden),
        torch.nn.ReLU(),
        torch.nn.Linear(hidden, hidden),
        torch.nn.ReLU(),
        torch.nn.Linear(hidden, N_CLASS),
    )
    pnet = torch.nn.Sequential(
        torch.nn.Linear(pfs.shape[1], pair_hidden),
        torch.nn.ReLU(),
        torch.nn.Linear(pair_hidden, N_SKIP),
    )
    table_raw = torch.nn.Parameter(torch.zeros(N_LABEL, N_LABEL))
    start_raw = torch.nn.Parameter(torch.zeros(N_LABEL))
    end_raw = torch.nn.Parameter(torch.zeros(N_LABEL))
    cat = torch.tensor(skip_category())
    ok = cat >= 0
    cat0 = cat.clamp(min=0)
    left = torch.arange(8, 0, -1)  # labels 0..7 = side -1, positions 8..1

    def tied() -> tuple[Any, Any, Any]:
        # mirror: label L -> 15 - L and the order reverses, so table[a, b] ~ table[15 - b, 15 - a]
        tab = 0.5 * (table_raw + table_raw.flip(0).flip(1).T)
        st = 0.5 * (start_raw + end_raw.flip(0))
        en = 0.5 * (end_raw + start_raw.flip(0))
        return tab, st, en

    def potentials(b: Any) -> tuple[Any, ...]:
        zp, zm = net(tt["xp"][b]), net(tt["xm"][b])
        un = torch.cat(
            [zm[..., left] + zp[..., :1], zp[..., 1:] + zm[..., :1]], dim=-1
        )  # (B, T, 16)
        sk = pnet(tt["pf"][b])  # (B, T-1, N_SKIP)
        tab, st, en = tied()
        pr = torch.where(ok, sk[..., cat0] + tab, torch.tensor(-1e4))  # (B, T-1, 16, 16)
        return un, pr, st, en, zp, zm

    params = list(net.parameters()) + list(pnet.parameters()) + [table_raw, start_raw, end_raw]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=wd)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs)
    gen = torch.Generator().manual_seed(seed)
    nb = len(n_of)
    for _ in range(epochs):
        perm = torch.randperm(nb, generator=gen)
        for k in range(0, nb, batch):
            b = perm[k : k + batch]
            un, pr, st, en, zp, zm = potentials(b)
            n = tt["n"][b]
            y = tt["y"][b]
            bi = torch.arange(len(b))
            alpha = un[:, 0] + st
            gold = un[bi, 0, y[:, 0]] + st[y[:, 0]]
            for i in range(1, un.shape[1]):
                live = (i < n)[:, None]
                new = un[:, i] + torch.logsumexp(alpha[:, :, None] + pr[:, i - 1], dim=1)
                alpha = torch.where(live, new, alpha)
                g = un[bi, i, y[:, i]] + pr[bi, i - 1, y[:, i - 1], y[:, i]]
                gold = gold + torch.where(live[:, 0], g, torch.zeros_like(g))
            last = y[bi, n - 1]
            nll = torch.logsumexp(alpha + en, dim=1) - (gold + en[last])
            ce = torch.nn.functional.cross_entropy(
                zp.reshape(-1, N_CLASS), tt["cp"][b].reshape(-1), ignore_index=-100
            )
            ce = ce + torch.nn.functional.cross_entropy(
                zm.reshape(-1, N_CLASS), tt["cm"][b].reshape(-1), ignore_index=-100
            )
            loss = nll.mean() + aux * ce
            opt.zero_grad()
            loss.backward()
            opt.step()
        sched.step()
    lin = [m for m in net if isinstance(m, torch.nn.Linear)]
    plin = [m for m in pnet if isinstance(m, torch.nn.Linear)]
    tab, st, en = (a.detach().numpy().astype(np.float64) for a in tied())
    chain = ChainModel(
        pmean,
        pstd,
        [m.weight.detach().numpy().T.astype(np.float64) for m in plin],
        [m.bias.detach().numpy().astype(np.float64) for m in plin],
        np.where(skip_category() >= 0, tab, 0.0),
        st,
        en,
    )
    return ToothClassifier(
        mean,
        std,
        [m.weight.detach().numpy().T.astype(np.float64) for m in lin],
        [m.bias.detach().numpy().astype(np.float64) for m in lin],
        chain=chain,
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
    """Entry point of the FDI classifier training command; returns the exit status."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data")
    ap.add_argument("--out", default="models/toothseg_fdi.npz")
    ap.add_argument("--aug", type=int, default=6)
    ap.add_argument("--epochs", type=int, default=80)
    ap.add_argument(
        "--temperature",
        type=float,
        default=1.0,
        help="logit temperature to store (benchmarks/bench_fdi.py fits it on held-out folds)",
    )
    ap.add_argument(
        "--independent", action="store_true", help="the per-tooth MLP without learned transitions"
    )
    ap.add_argument(
        "--features", default=None, help="cache of the extracted records (.npy pickle-free npz)"
    )
    args = ap.parse_args(argv)
    t0 = time.time()
    recs = extract(Path(args.data), args.aug, log=lambda s: print(s, file=sys.stderr, flush=True))
    if args.independent:  # the per-tooth MLP alone (the model before the structured one)
        x, y = samples(recs, (0.9, 1.0, 1.1))
        clf = train_mlp(x, y, epochs=args.epochs)
        n = len(x)
    else:
        seqs = chain_sequences(recs, (0.9, 1.0, 1.1))
        clf = train_chain(seqs, epochs=args.epochs)
        n = len(seqs["n"])
    clf.temperature = args.temperature
    clf.meta = {
        "scans": str(sum(r["aug"] == 0 for r in recs)),
        "aug": str(args.aug),
        "epochs": str(args.epochs),
        "seconds": f"{time.time() - t0:.0f}",
    }
    clf.save(args.out)
    print(f"wrote {args.out} ({n} samples, {time.time() - t0:.0f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
