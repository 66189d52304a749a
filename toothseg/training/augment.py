"""Batch augmentation of geometry images on torch tensors (CPU, vectorised).

Paper 000 §3.2, with pixel ranges given at 256×1024 and scaled to the training
resolution:

* rotation α uniform in [-10°, 10°] ∪ [170°, 190°] about the image centre;
* horizontal and vertical flips (p = 0.5 each);
* translation: ±100 px along the long (1024 px) axis and ±20 px along the short
  (256 px) axis.  The paper writes ``dx ∈ [-20, 20], dy ∈ [-100, 100]`` without
  fixing which axis is x; a 100 px shift across a 256 px high image would push
  the arch out of frame, so the large range is applied along the arch;
* sinusoidal warps in both directions (Eq. 8): ``x_t = x + a sin(π T y + φ)``,
  a ∈ [10, 15] px, T ∈ [0.005, 0.01] px⁻¹, and the same with x and y swapped;

plus, for real-scan robustness: curvature-contrast jitter (gain / offset / gamma on
the normalised image), simulated scanner resolution (Gaussian blur and noise),
flat "holes" (hole-filled patches have ~zero curvature) and high-curvature
"islands" on the gum (debris the model must call background).

All geometric transforms go into one sampling grid per image, applied with
``torch.nn.functional.grid_sample`` (bilinear for the image, nearest for targets).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass
class AugmentConfig:
    """Probabilities and ranges (pixel ranges at 256×1024)."""

    p_small_rotation: float = 0.5  # else α ∈ {0°, 180°}
    max_rotation_deg: float = 10.0
    p_rot180: float = 0.5
    p_hflip: float = 0.5
    p_vflip: float = 0.5
    shift_long: float = 100.0
    shift_short: float = 20.0
    p_warp: float = 0.5  # per direction
    warp_amp: tuple[float, float] = (10.0, 15.0)
    warp_T: tuple[float, float] = (0.005, 0.01)
    p_contrast: float = 0.8
    p_blur: float = 0.3
    max_blur_sigma: float = 1.0  # in training-resolution pixels
    p_noise: float = 0.3
    max_noise: float = 0.1
    p_holes: float = 0.2
    p_islands: float = 0.2


def _uniform(n: int, lo: float, hi: float, g: torch.Generator) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=g)


def _bernoulli(n: int, p: float, g: torch.Generator) -> torch.Tensor:
    return torch.rand(n, generator=g) < p


def sampling_grid(n: int, h: int, w: int, cfg: AugmentConfig, g: torch.Generator) -> torch.Tensor:
    """Random source coordinates for every output pixel.

    Returns
    -------
    grid : (n, h, w, 2) float32
        Normalised ``(x, y)`` in [-1, 1] for ``grid_sample(align_corners=False)``.
    """
    sx = w / 1024.0  # pixel scale relative to 256×1024
    sy = h / 256.0
    ys = torch.arange(h, dtype=torch.float32) - (h - 1) / 2
    xs = torch.arange(w, dtype=torch.float32) - (w - 1) / 2
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    xx = xx.expand(n, h, w)
    yy = yy.expand(n, h, w)
    # rotation (about the centre); work in 256×1024-pixel units so angles are true
    small = _bernoulli(n, cfg.p_small_rotation, g)
    ang = torch.where(
        small, _uniform(n, -cfg.max_rotation_deg, cfg.max_rotation_deg, g), torch.zeros(n)
    )
    ang = ang + 180.0 * _bernoulli(n, cfg.p_rot180, g).float()
    a = ang * math.pi / 180.0
    c, s = torch.cos(a)[:, None, None], torch.sin(a)[:, None, None]
    xf, yf = xx / sx, yy / sy
    xr = c * xf - s * yf
    yr = s * xf + c * yf
    # flips
    xr = torch.where(_bernoulli(n, cfg.p_hflip, g)[:, None, None], -xr, xr)
    yr = torch.where(_bernoulli(n, cfg.p_vflip, g)[:, None, None], -yr, yr)
    # translation
    xr = xr + _uniform(n, -cfg.shift_long, cfg.shift_long, g)[:, None, None]
    yr = yr + _uniform(n, -cfg.shift_short, cfg.shift_short, g)[:, None, None]
    # sinusoidal warps (Eq. 8), both directions
    for along_x in (True, False):
        on = _bernoulli(n, cfg.p_warp, g).float()[:, None, None]
        amp = _uniform(n, *cfg.warp_amp, g)[:, None, None] * on
        per = _uniform(n, *cfg.warp_T, g)[:, None, None]
        phase = _uniform(n, 0.0, 2 * math.pi, g)[:, None, None]
        if along_x:
            xr = xr + amp * torch.sin(math.pi * per * yr + phase)
        else:
            yr = yr + amp * torch.sin(math.pi * per * xr + phase)
    # back to normalised coordinates of the training-resolution image
    gx = (xr * sx + (w - 1) / 2 + 0.5) / w * 2 - 1
    gy = (yr * sy + (h - 1) / 2 + 0.5) / h * 2 - 1
    return torch.stack([gx, gy], dim=-1).float()


def _gauss_kernel(sigma: float) -> torch.Tensor:
    r = max(1, int(math.ceil(2.5 * sigma)))
    t = torch.arange(-r, r + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    return k / k.sum()


def _blobs(
    n_blobs: int, h: int, w: int, rmin: float, rmax: float, g: torch.Generator
) -> torch.Tensor:
    """Union of random ellipses, (h, w) bool."""
    yy = torch.arange(h, dtype=torch.float32)[:, None]
    xx = torch.arange(w, dtype=torch.float32)[None, :]
    m = torch.zeros(h, w, dtype=torch.bool)
    for _ in range(n_blobs):
        cy, cx = float(torch.rand(1, generator=g)) * h, float(torch.rand(1, generator=g)) * w
        ry = rmin + (rmax - rmin) * float(torch.rand(1, generator=g))
        rx = ry * (0.5 + 1.5 * float(torch.rand(1, generator=g)))
        m |= ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1.0
    return m


def augment_batch(
    image: torch.Tensor,
    targets: torch.Tensor,
    fill: torch.Tensor,
    cfg: AugmentConfig | None = None,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Augment a batch.

    Parameters
    ----------
    image : (N, 1, H, W) float32
        Contrast-normalised geometry images.
    targets : (N, K, H, W) float32
        Channel 0 tooth mask {0,1}, 1 core mask {0,1}, 2 loss weight (ρ / 1 / 0).
    fill : (N,) float32
        Value of empty pixels of each image (used outside the frame).
    cfg : AugmentConfig
    generator : torch.Generator

    Returns
    -------
    image : (N, 1, H, W) float32
    targets : (N, K, H, W) float32
        Pixels moved in from outside the frame are background with weight 1.
    """
    cfg = cfg or AugmentConfig()
    g = generator or torch.Generator().manual_seed(0)
    if image.ndim != 4 or image.shape[1] != 1:
        raise ValueError(f"image must be (N, 1, H, W), got {tuple(image.shape)}")
    n, _, h, w = image.shape
    grid = sampling_grid(n, h, w, cfg, g)
    f = fill.view(n, 1, 1, 1).float()
    img = (
        F.grid_sample(image - f, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        + f
    )
    tg = targets.clone()
    tg[:, 2] -= 1.0  # so that padding gives weight 1
    tg = F.grid_sample(tg, grid, mode="nearest", padding_mode="zeros", align_corners=False)
    tg[:, 2] += 1.0

    # --- intensity: contrast gain / offset / gamma around the fill (flat) level
    std = img.flatten(1).std(dim=1).clamp_min(1e-3).view(n, 1, 1, 1)
    on = _bernoulli(n, cfg.p_contrast, g).view(n, 1, 1, 1)
    gain = torch.exp(_uniform(n, math.log(0.7), math.log(1.4), g)).view(n, 1, 1, 1)
    off = (_uniform(n, -0.15, 0.15, g)).view(n, 1, 1, 1) * std
    gamma = torch.exp(_uniform(n, math.log(0.8), math.log(1.25), g)).view(n, 1, 1, 1)
    z = (img - f) / std
    z2 = torch.sign(z) * z.abs().clamp_min(1e-6).pow(gamma) * gain
    img = torch.where(on, z2 * std + f + off, img)

    # --- simulated resolution: blur and noise
    for i in torch.nonzero(_bernoulli(n, cfg.p_blur, g)).flatten().tolist():
        sig = 0.3 + (cfg.max_blur_sigma - 0.3) * float(torch.rand(1, generator=g))
        k = _gauss_kernel(sig)
        r = k.numel() // 2
        x = F.pad(img[i : i + 1], (r, r, r, r), mode="replicate")
        x = F.conv2d(x, k.view(1, 1, 1, -1))
        img[i : i + 1] = F.conv2d(x, k.view(1, 1, -1, 1))
    non = _bernoulli(n, cfg.p_noise, g).float().view(n, 1, 1, 1)
    sig_n = _uniform(n, 0.0, cfg.max_noise, g).view(n, 1, 1, 1) * std
    img = img + non * sig_n * torch.randn(img.shape, generator=g)

    # --- holes (flat, hole-filled patches) and islands (debris on the gum)
    sy = h / 256.0
    for i in range(n):
        if float(torch.rand(1, generator=g)) < cfg.p_holes:
            m = _blobs(1 + int(torch.randint(3, (1,), generator=g)), h, w, 3 * sy, 12 * sy, g)
            img[i, 0][m] = f[i, 0, 0, 0]
        if float(torch.rand(1, generator=g)) < cfg.p_islands:
            m = _blobs(1 + int(torch.randint(4, (1,), generator=g)), h, w, 1.5 * sy, 5 * sy, g)
            m &= tg[i, 0] < 0.5
            if bool(m.any()):
                img[i, 0][m] = f[i, 0, 0, 0] + std[i, 0, 0, 0] * 2.0 * torch.randn(
                    int(m.sum()), generator=g
                )
    return img.contiguous(), tg.contiguous()
