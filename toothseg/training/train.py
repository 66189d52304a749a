"""Training loop of the tooth U-Net: progress bar, resumable checkpoint, ONNX export.

Entry points
------------
``main(argv)``
    argparse CLI (``toothseg train DATA_DIR --out model.onnx ...`` forwards here,
    or ``python -m toothseg.training.train``).
``run_training(data_dir, out, ...)``
    The same as a function; returns a summary dict.
``train_arrays(train, val, cfg)``
    Core loop on in-memory :class:`~toothseg.training.dataset_targets.Arrays` (used by CV).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from toothseg.auto.decode import decode_probs
from toothseg.errors import DatasetError
from toothseg.training.augment import AugmentConfig, augment_batch
from toothseg.training.dataset import build_cache, default_cache_dir
from toothseg.training.dataset_targets import Arrays, load_arrays
from toothseg.training.dataset_variants import build_synthetic_cache, build_variant_cache
from toothseg.training.loss import boundary_weighted_loss
from toothseg.training.pixel_metrics import instance_scores, pixel_accuracy
from toothseg.training.unet import UNet, count_parameters


@dataclass
class TrainConfig:
    """Hyper-parameters of one training run."""

    minutes: float | None = 30.0  # wall-clock budget (cosine LR follows elapsed time)
    epochs: float | None = None  # alternatively a fixed number of epochs
    batch: int = 8
    lr: float = 3e-3
    weight_decay: float = 1e-4
    base: int = 16
    depth: int = 4
    outputs: str = "background,tooth,core"
    core_weight: float = 0.5
    dice_weight: float = 0.0
    bf16: bool | None = None  # None: bf16 autocast only where the CPU runs it natively
    channels_last: bool = True
    threads: int = 2
    seed: int = 0
    scale: int = 2
    warmup: float = 0.03
    crop_width: int | None = None  # random horizontal crops (training-resolution px)
    checkpoint: str | None = None
    checkpoint_every_s: float = 60.0
    progress: bool = True
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    @property
    def n_out(self) -> int:
        return len(self.outputs.split(","))


def cpu_bf16_is_fast() -> bool:
    """Whether bf16 autocast speeds up CPU training here.

    oneDNN runs bf16 convolutions with AVX-512 (natively with AVX512-BF16 / AMX);
    on an AVX2-only CPU it falls back to a reference path that was measured 8x
    *slower* than fp32 (38.6 vs 4.6 s per batch-8 step at 128x512, 1 thread, AMD
    EPYC Zen 1), so a wall-clock budget then buys a fraction of the steps.
    """
    cap = str(torch.backends.cpu.get_cpu_capability()).upper()
    return cap.startswith("AVX512") or "AMX" in cap


def resolve_bf16(cfg: TrainConfig) -> TrainConfig:
    """``cfg`` with ``bf16=None`` replaced by :func:`cpu_bf16_is_fast`."""
    return cfg if cfg.bf16 is not None else replace(cfg, bf16=cpu_bf16_is_fast())


def build_net(cfg: TrainConfig) -> UNet:
    """The U-Net for ``cfg`` (seeded)."""
    torch.manual_seed(cfg.seed)
    return UNet(1, cfg.n_out, base=cfg.base, depth=cfg.depth)


def _lr_at(frac: float, cfg: TrainConfig) -> float:
    if frac < cfg.warmup:
        return cfg.lr * max(frac / cfg.warmup, 0.02)
    f = (frac - cfg.warmup) / max(1e-9, 1 - cfg.warmup)
    return cfg.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(f, 1.0))))


def predict_arrays(net: UNet, image: np.ndarray, cfg: TrainConfig, batch: int = 8) -> np.ndarray:
    """Logits for ``image`` (N, 1, h, w) -> (N, C, h, w) float32 (eval mode, fp32)."""
    net.eval()
    outs = []
    with torch.no_grad():
        for i in range(0, image.shape[0], batch):
            x = torch.from_numpy(image[i : i + batch])
            outs.append(net(x).float().numpy())
    return np.concatenate(outs)


def evaluate(net: UNet, arr: Arrays, cfg: TrainConfig) -> dict[str, Any]:
    """Pixel metrics of ``net`` on ``arr`` (at the training resolution).

    Returns
    -------
    dict
        ``pixel_acc`` (tooth vs background against the shrunk masks, pixels with
        weight 0 ignored), and for each decoder (``cc``: connected components of
        the tooth mask; ``ws``: core-seeded watershed, 3-channel models only)
        ``teeth``, ``found`` (IoU > 0.5), ``merged``, ``split``, ``spurious``.
    """
    logits = predict_arrays(net, arr.image, cfg)
    d = np.clip(logits[:, 1] - logits[:, 0], -60, 60)
    prob = 1 / (1 + np.exp(-d))
    accs = [
        pixel_accuracy(prob[i] > 0.5, arr.targets[i, 0], arr.targets[i, 2])
        for i in range(len(prob))
    ]
    res: dict[str, Any] = {"pixel_acc": float(np.mean(accs)), "pixel_acc_min": float(np.min(accs))}
    decoders = ["cc"] + (["ws"] if logits.shape[1] == 3 else [])
    for dec in decoders:
        tot = {"teeth": 0, "found": 0, "merged": 0, "split": 0, "spurious": 0}
        for i in range(len(prob)):
            core = 1 / (1 + np.exp(-np.clip(logits[i, 2], -60, 60))) if dec == "ws" else None
            inst = decode_probs(prob[i], core)
            s = instance_scores(inst, arr.instances[i])
            for k in tot:
                tot[k] += s[k]
        res[dec] = tot
    return res


def _save_ckpt(path: Path, state: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def train_arrays(
    train: Arrays, val: Arrays | None, cfg: TrainConfig, resume: bool = False, log: Any = None
) -> tuple[UNet, dict[str, Any]]:
    """Train on in-memory arrays.

    Parameters
    ----------
    train : Arrays
    val : Arrays or None
        Evaluated at the end (and logged).
    cfg : TrainConfig
    resume : bool
        Continue from ``cfg.checkpoint`` if it exists.
    log : callable(str) or None

    Returns
    -------
    net : UNet (eval mode, fp32)
    summary : dict
    """
    from tqdm import tqdm

    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    cfg = resolve_bf16(cfg)
    torch.set_num_threads(max(1, int(cfg.threads)))
    n = train.image.shape[0]
    if n == 0:
        raise DatasetError("empty training set")
    steps_per_epoch = max(1, math.ceil(n / cfg.batch))
    total_steps = int(round(cfg.epochs * steps_per_epoch)) if cfg.epochs else None
    budget_s = None if total_steps else float(cfg.minutes or 30.0) * 60.0
    net = build_net(cfg)
    if cfg.channels_last:
        net = net.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    step, elapsed, history = 0, 0.0, []
    ckpt = Path(cfg.checkpoint) if cfg.checkpoint else None
    cfg_key = json.dumps(
        {k: v for k, v in asdict(cfg).items() if k not in ("checkpoint", "progress")},
        sort_keys=True,
        default=str,
    )
    if resume and ckpt is not None and ckpt.exists():
        st = torch.load(ckpt, weights_only=False)
        if st.get("cfg_key") != cfg_key:
            log(f"checkpoint {ckpt} was written with other settings; starting afresh")
        else:
            net.load_state_dict(st["net"])
            opt.load_state_dict(st["opt"])
            step, elapsed, history = st["step"], st["elapsed"], st["history"]
            gen.set_state(st["gen"])
            rng.bit_generator.state = st["rng"]
            log(f"resumed from {ckpt} at step {step} ({elapsed / 60:.1f} min)")
    x_all = torch.from_numpy(train.image)
    y_all = torch.from_numpy(train.targets)
    f_all = torch.from_numpy(train.fill)
    bar = tqdm(
        total=total_steps if total_steps else int(budget_s or 0),
        initial=step if total_steps else int(elapsed),
        unit="step" if total_steps else "s",
        disable=not cfg.progress,
        dynamic_ncols=True,
        desc="train",
    )
    perm: np.ndarray = rng.permutation(n)
    pos = (step * cfg.batch) % n
    last_ckpt = time.perf_counter()
    t_start = time.perf_counter() - elapsed
    ema = None

    def snapshot() -> dict[str, Any]:
        """Everything a resumed run needs (read at call time)."""
        return {
            "net": net.state_dict(),
            "opt": opt.state_dict(),
            "step": step,
            "elapsed": elapsed,
            "history": history,
            "gen": gen.get_state(),
            "rng": rng.bit_generator.state,
            "cfg_key": cfg_key,
        }

    net.train()
    while True:
        frac = step / total_steps if total_steps else elapsed / float(budget_s or 1.0)
        if frac >= 1.0:
            break
        for g in opt.param_groups:
            g["lr"] = _lr_at(frac, cfg)
        if pos + cfg.batch > n:
            perm, pos = rng.permutation(n), 0
        idx = torch.from_numpy(perm[pos : pos + cfg.batch].copy())
        pos += cfg.batch
        xb, yb = augment_batch(x_all[idx], y_all[idx], f_all[idx], cfg.augment, gen)
        if cfg.crop_width and cfg.crop_width < xb.shape[-1]:
            cw = int(cfg.crop_width)
            x0 = torch.randint(0, xb.shape[-1] - cw + 1, (xb.shape[0],), generator=gen).tolist()
            xb = torch.stack([xb[i, :, :, o : o + cw] for i, o in enumerate(x0)])
            yb = torch.stack([yb[i, :, :, o : o + cw] for i, o in enumerate(x0)])
        if cfg.channels_last:
            xb = xb.contiguous(memory_format=torch.channels_last)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bool(cfg.bf16)):
            logits = net(xb)
        loss = boundary_weighted_loss(
            logits.float(), yb[:, 0], yb[:, 2], yb[:, 1], cfg.core_weight, cfg.dice_weight
        )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
        opt.step()
        step += 1
        now = time.perf_counter()
        new_elapsed = now - t_start
        lv = float(loss.detach())
        ema = lv if ema is None else 0.95 * ema + 0.05 * lv
        bar.update(1 if total_steps else int(new_elapsed) - int(elapsed))
        elapsed = new_elapsed
        if step % 20 == 0:
            bar.set_postfix(loss=f"{ema:.4f}", step=step)
            history.append({"step": step, "elapsed_s": round(elapsed, 1), "loss": round(ema, 5)})
        if ckpt is not None and now - last_ckpt > cfg.checkpoint_every_s:
            _save_ckpt(ckpt, snapshot())
            last_ckpt = now
    bar.close()
    net = net.to(memory_format=torch.contiguous_format).float().eval()  # type: ignore[call-overload]
    if ckpt is not None:
        _save_ckpt(ckpt, snapshot())
    summary: dict[str, Any] = {
        "steps": step,
        "epochs": round(step * cfg.batch / n, 2),
        "minutes": round(elapsed / 60, 2),
        "s_per_step": round(elapsed / max(step, 1), 3),
        "final_loss": history[-1]["loss"] if history else None,
        "n_train": n,
        "params": count_parameters(net),
    }
    if val is not None and val.image.shape[0] > 0:
        summary["val"] = evaluate(net, val, cfg)
        log(f"validation: {json.dumps(summary['val'])}")
    return net, summary


def recipe_string(cfg: TrainConfig, n_real: int, n_syn: int, summary: dict[str, Any]) -> str:
    """Short ``training`` metadata string."""
    h, w = 256 // cfg.scale, 1024 // cfg.scale
    return (
        f"UNet base{cfg.base} depth{cfg.depth} at {h}x{w}, {summary.get('steps')} steps "
        f"x batch {cfg.batch} "
        f"({summary.get('minutes')} min CPU{' bf16' if cfg.bf16 else ''}), AdamW lr "
        f"{cfg.lr} cosine, Eq.7 CE rho=20 + {cfg.core_weight} core BCE, paper-000 aug + "
        "contrast/blur/noise/holes/islands, "
        f"{n_real} real + {n_syn} synthetic scans, seed {cfg.seed}"
    )


def parse_resolution(res: str) -> int:
    """``"128x512"`` -> scale 2, ``"256x1024"`` -> 1."""
    try:
        h, w = (int(t) for t in res.lower().split("x"))
    except ValueError as exc:
        raise DatasetError(f"resolution must look like 128x512, got {res!r}") from exc
    if (h, w) == (256, 1024):
        return 1
    if (h, w) == (128, 512):
        return 2
    raise DatasetError(f"resolution {res} not supported (use 128x512 or 256x1024)")


def run_training(
    data_dir: str | Path | None,
    out: str | Path,
    *,
    cache: str | Path | None = None,
    minutes: float | None = 30.0,
    epochs: float | None = None,
    resolution: str = "128x512",
    resume: bool = False,
    seed: int = 0,
    synthetic: int = 0,
    variants: int = 0,
    batch: int = 8,
    base: int = 16,
    outputs: str = "background,tooth,core",
    threads: int = 2,
    bf16: bool | None = None,
    checkpoint: str | Path | None = None,
    progress: bool = True,
    lr: float = 3e-3,
) -> dict[str, Any]:
    """Build the cache, train, export ``out`` (ONNX) and return a summary.

    Parameters
    ----------
    data_dir : path or None
        Folder of labelled scans (Teeth3DS JSON beside each mesh); None = synthetic only.
    out : path
        ONNX file to write.
    cache : path or None
        Cache folder (default ``~/.cache/toothseg/dataset``).
    minutes, epochs : float or None
        Wall-clock budget or number of epochs (epochs wins when given).
    resolution : str
        ``128x512`` (default) or ``256x1024``.
    resume : bool
        Continue from the checkpoint (default ``<cache>/../checkpoints/<out stem>.pt``).
    seed, synthetic, batch, base, outputs, threads, bf16, lr
        See :class:`TrainConfig`; ``synthetic`` = number of synthetic jaws to add;
        ``bf16=None`` uses bf16 autocast only where the CPU has AVX-512
        (:func:`cpu_bf16_is_fast`).
    variants : int
        Resolution / noise variants per real scan to add
        (:func:`toothseg.training.dataset_variants.build_variant_cache`: Loop or midpoint
        subdivision to 64k-256k faces, 0-25 µm noise, decimated back to the training
        scale exactly as the pipeline does for a fine scan).

    Returns
    -------
    dict with ``onnx`` metadata and training summary.
    """
    cdir = Path(cache) if cache is not None else default_cache_dir()
    paths: list[Path] = []
    if data_dir is not None:
        paths = build_cache(
            data_dir,
            cdir,
            progress=lambda i, n, s: print(f"cache {i}/{n} {s}", file=sys.stderr, flush=True),
        )
    syn = build_synthetic_cache(synthetic, cdir, seed=seed) if synthetic > 0 else []
    if variants > 0 and data_dir is not None:
        paths = paths + build_variant_cache(data_dir, cdir, variants, seed=seed)
    if not paths and not syn:
        raise DatasetError("nothing to train on: give DATA_DIR and/or --synthetic N")
    scale = parse_resolution(resolution)
    arr = load_arrays(paths + syn, scale=scale)
    ck = Path(checkpoint) if checkpoint else cdir.parent / "checkpoints" / f"{Path(out).stem}.pt"
    cfg = resolve_bf16(
        TrainConfig(
            minutes=minutes,
            epochs=epochs,
            batch=batch,
            base=base,
            outputs=outputs,
            threads=threads,
            bf16=bf16,
            seed=seed,
            scale=scale,
            checkpoint=str(ck),
            progress=progress,
            lr=lr,
        )
    )
    net, summary = train_arrays(arr, None, cfg, resume=resume)
    from toothseg.training.export import export_onnx

    meta = export_onnx(
        net, out, outputs, scale=scale, training=recipe_string(cfg, len(paths), len(syn), summary)
    )
    summary["onnx"] = meta
    summary["out"] = str(out)
    return summary


def build_parser() -> argparse.ArgumentParser:
    """Arguments of ``toothseg train``."""
    p = argparse.ArgumentParser(
        prog="toothseg train", description="Train the tooth U-Net and export ONNX."
    )
    p.add_argument(
        "data_dir", nargs="?", default=None, help="folder of NAME.ply + NAME.json (Teeth3DS)"
    )
    p.add_argument("--out", required=True, help="ONNX file to write")
    p.add_argument("--cache", default=None, help="cache folder (default ~/.cache/toothseg/dataset)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--minutes", type=float, default=None, help="wall-clock budget (default 30)")
    g.add_argument("--epochs", type=float, default=None, help="number of epochs instead of minutes")
    p.add_argument("--resolution", default="128x512", help="128x512 (default) or 256x1024")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint")
    p.add_argument("--checkpoint", default=None, help="checkpoint file")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--synthetic", type=int, default=0, help="number of synthetic jaws to add")
    p.add_argument(
        "--variants",
        type=int,
        default=0,
        help="resolution / noise variants per real scan to add (scanner-resolution augmentation)",
    )
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--base", type=int, default=16, help="U-Net base width")
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument(
        "--outputs",
        default="background,tooth,core",
        choices=["background,tooth", "background,tooth,core"],
    )
    p.add_argument("--threads", type=int, default=2)
    prec = p.add_mutually_exclusive_group()
    prec.add_argument(
        "--fp32",
        dest="bf16",
        action="store_false",
        default=None,
        help="no bf16 autocast (default: bf16 only where the CPU has AVX-512)",
    )
    prec.add_argument("--bf16", dest="bf16", action="store_true", help="force bf16 autocast")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit status."""
    a = build_parser().parse_args(argv)
    minutes = a.minutes if a.minutes is not None else (None if a.epochs else 30.0)
    summary = run_training(
        a.data_dir,
        a.out,
        cache=a.cache,
        minutes=minutes,
        epochs=a.epochs,
        resolution=a.resolution,
        resume=a.resume,
        seed=a.seed,
        synthetic=a.synthetic,
        variants=a.variants,
        batch=a.batch,
        base=a.base,
        outputs=a.outputs,
        threads=a.threads,
        bf16=a.bf16,
        checkpoint=a.checkpoint,
        progress=not a.no_progress,
        lr=a.lr,
    )
    print(json.dumps(summary, indent=1, default=str))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
