"""Loss of the tooth U-Net.

Paper 000 Eq. 7: pixel-wise cross entropy where boundary pixels weigh ρ (= 20) and
all others 1, normalised by the total weight.  The optional third channel (tooth
*core*, see :mod:`toothseg.auto.decode`) adds a binary cross entropy with the same weights.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def boundary_weighted_loss(
    logits: torch.Tensor,
    tooth: torch.Tensor,
    weight: torch.Tensor,
    core: torch.Tensor | None = None,
    core_weight: float = 0.5,
    dice_weight: float = 0.0,
) -> torch.Tensor:
    """Weighted cross entropy (Eq. 7) + optional core BCE + optional soft Dice.

    Parameters
    ----------
    logits : (N, C, H, W) float
        C = 2 or 3.
    tooth : (N, H, W) float or long in {0, 1}
        Shrunk tooth mask.
    weight : (N, H, W) float
        ρ on boundary pixels, 1 elsewhere (0 to ignore a pixel).
    core : (N, H, W) float in {0, 1} or None
        Core target; required when C == 3.
    core_weight, dice_weight : float

    Returns
    -------
    scalar tensor
    """
    if logits.ndim != 4 or logits.shape[1] not in (2, 3):
        raise ValueError(f"logits must be (N, 2|3, H, W), got {tuple(logits.shape)}")
    logits = logits.float()
    t = tooth.long()
    wsum = weight.sum().clamp_min(1.0)
    ce = F.cross_entropy(logits[:, :2], t, reduction="none")
    loss = (ce * weight).sum() / wsum
    if logits.shape[1] == 3:
        if core is None:
            raise ValueError("a 3-channel model needs the core target")
        bce = F.binary_cross_entropy_with_logits(logits[:, 2], core.float(), reduction="none")
        loss = loss + core_weight * (bce * weight).sum() / wsum
    if dice_weight > 0:
        p = torch.softmax(logits[:, :2], dim=1)[:, 1]
        tf = t.float()
        inter = (p * tf).sum(dim=(1, 2))
        dice = 1 - (2 * inter + 1) / (p.sum(dim=(1, 2)) + tf.sum(dim=(1, 2)) + 1)
        loss = loss + dice_weight * dice.mean()
    return loss
