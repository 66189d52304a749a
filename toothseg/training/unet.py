"""A compact U-Net for the geometry image (paper 000 §3.2, sized for CPU)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class _Block(nn.Sequential):
    def __init__(self, cin: int, cout: int) -> None:
        super().__init__(
            nn.Conv2d(cin, cout, 3, padding=1, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
            nn.Conv2d(cout, cout, 3, padding=1, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
        )


class UNet(nn.Module):
    """U-Net with ``depth`` 2× poolings and ``base`` channels at the top level.

    Parameters
    ----------
    in_channels : int
    out_channels : int
        2 (background, tooth) or 3 (background, tooth, core); see :mod:`toothseg.auto.decode`.
    base : int
    depth : int
        Number of poolings; H and W must be divisible by ``2**depth``.

    Shapes
    ------
    forward : (N, in_channels, H, W) float32 -> (N, out_channels, H, W) float32 logits
    """

    def __init__(
        self, in_channels: int = 1, out_channels: int = 3, base: int = 16, depth: int = 4
    ) -> None:
        super().__init__()
        chans = [base * 2**i for i in range(depth + 1)]
        self.depth = depth
        self.down = nn.ModuleList()
        cin = in_channels
        for c in chans:
            self.down.append(_Block(cin, c))
            cin = c
        self.up = nn.ModuleList()
        self.upconv = nn.ModuleList()
        for i in range(depth, 0, -1):
            self.upconv.append(nn.ConvTranspose2d(chans[i], chans[i - 1], 2, stride=2))
            self.up.append(_Block(2 * chans[i - 1], chans[i - 1]))
        self.head = nn.Conv2d(chans[0], out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for i, blk in enumerate(self.down):
            x = blk(x)
            if i < self.depth:
                skips.append(x)
                x = F.max_pool2d(x, 2)
        for upc, blk in zip(self.upconv, self.up, strict=True):
            x = upc(x)
            x = blk(torch.cat([x, skips.pop()], dim=1))
        logits: torch.Tensor = self.head(x)
        return logits


class ExportWrapper(nn.Module):
    """Full-resolution I/O around a net trained at ``1/scale`` resolution.

    ``(N, 1, H, W)`` -> average-pool by ``scale`` -> net -> bilinear upsample of the
    logits by ``scale`` -> ``(N, C, H, W)``.  The pooling is exactly the area
    downsampling used to build the training images.
    """

    def __init__(self, net: nn.Module, scale: int = 2) -> None:
        super().__init__()
        self.net = net
        self.scale = int(scale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.scale > 1:
            x = F.avg_pool2d(x, self.scale)
        y: torch.Tensor = self.net(x)
        if self.scale > 1:
            y = F.interpolate(
                y, scale_factor=float(self.scale), mode="bilinear", align_corners=False
            )
        return y


def count_parameters(net: nn.Module) -> int:
    """Number of trainable parameters."""
    return int(sum(p.numel() for p in net.parameters() if p.requires_grad))
