"""FDI numbers of CT teeth from the patient frame (RAS+ mm).

* Jaw: the arches' plane is fitted to the tooth centroids (its normal is the principal axis
  of least variance, turned towards +S). Teeth whose long axis points down (crown towards
  -S) are upper teeth, up are lower ones; where the axes are ambiguous (within 30° of the
  plane) the tooth goes to the side of the occlusal plane its centroid lies on.
* Side: patient right is +x in RAS, so quadrants 1 and 4 lie at x greater than the
  midline. The midline is the vertex of a parabola y = a + b x + c x² fitted to each jaw's
  centroids in the arch plane (y anterior).
* Order and missing teeth: each quadrant's teeth are sorted away from the midline and their
  cumulative distance along the arch (centroid to centroid, from the midline) is aligned
  to the typical centre positions of teeth 1..8 (mesiodistal widths) by dynamic
  programming, allowing gaps; a per-quadrant arch scale is searched over 0.8-1.25, and the
  tooth volume (log) is a second cost, so a molar is not mistaken for a premolar.
"""

from __future__ import annotations

import numpy as np

# typical mesiodistal widths (mm) and volumes (mm³) of teeth 1..8
UPPER_WIDTHS = np.array([8.5, 6.5, 7.5, 7.0, 6.5, 10.0, 9.0, 8.5])
LOWER_WIDTHS = np.array([5.2, 5.8, 7.0, 7.0, 7.0, 11.0, 10.5, 10.0])
UPPER_VOLUMES = np.array([500.0, 350.0, 600.0, 480.0, 430.0, 950.0, 820.0, 650.0])
LOWER_VOLUMES = np.array([280.0, 330.0, 520.0, 430.0, 460.0, 900.0, 800.0, 700.0])


def _align(
    pos: np.ndarray,
    logv: np.ndarray,
    expected: np.ndarray,
    exp_logv: np.ndarray,
    sigma_pos: float = 2.5,
    sigma_v: float = 0.35,
) -> tuple[float, list[int]]:
    """Monotone assignment of observed teeth (sorted) to slots 0..7 minimising the cost."""
    n, m = len(pos), len(expected)
    if n > m:
        n = m
        pos, logv = pos[:m], logv[:m]
    cost = ((pos[:, None] - expected[None]) / sigma_pos) ** 2 + (
        (logv[:, None] - exp_logv[None]) / sigma_v
    ) ** 2
    inf = np.inf
    dp = np.full((n + 1, m + 1), inf)
    dp[0, :] = 0.0
    back = np.zeros((n + 1, m + 1), np.int8)
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            take = dp[i - 1, j - 1] + cost[i - 1, j - 1]
            skip = dp[i, j - 1]
            if take <= skip:
                dp[i, j], back[i, j] = take, 1
            else:
                dp[i, j], back[i, j] = skip, 0
    slots = [0] * n
    i, j = n, m
    while i > 0:
        if back[i, j] == 1:
            slots[i - 1] = j - 1
            i -= 1
        j -= 1
    return float(dp[n, m]), slots


def _arch_positions(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Signed arc length (mm) of each tooth along a parabola v = a + b u + c u² fitted to the
    centroids, from the parabola's vertex, positive towards +u (patient right).
    """
    if len(u) >= 4:
        coef = np.polyfit(u, v, 2)
        if coef[0] < -1e-3:
            mid = -coef[1] / (2 * coef[0])
            # arc length of v = c (u - mid)² + ...: integral of sqrt(1 + (2c t)²) dt
            k = 2 * coef[0]

            def arc(t: np.ndarray) -> np.ndarray:
                z = k * t
                result: np.ndarray = (z * np.sqrt(1 + z * z) + np.arcsinh(z)) / (2 * k)
                return result

            return arc(u - mid)
    centred: np.ndarray = u - float(np.median(u))
    return centred


def _arch_frame(centroids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R, A, S)-like orthonormal frame of the arch plane: x towards patient right, y anterior."""
    c = centroids - centroids.mean(0)
    if len(centroids) >= 3:
        _, vec = np.linalg.eigh(np.cov(c.T))
        n = vec[:, 0]
    else:
        n = np.array([0.0, 0.0, 1.0])
    if n[2] < 0:
        n = -n
    if abs(n[2]) < 0.5:  # a degenerate spread: trust the patient frame
        n = np.array([0.0, 0.0, 1.0])
    x = np.array([1.0, 0.0, 0.0]) - n * n[0]
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    return x, y, n


def assign_fdi(
    centroids: np.ndarray, axes: np.ndarray, volumes: np.ndarray, jaw: str = "both"
) -> np.ndarray:
    """FDI number of every tooth.

    Parameters
    ----------
    centroids : (n, 3) float64 RAS mm
    axes : (n, 3) float64 unit long axes, apex -> crown
    volumes : (n,) float64 mm³
    jaw : ``"both"``, ``"upper"`` or ``"lower"``: with one jaw named, every tooth is given to it.

    Returns
    -------
    (n,) int32 FDI numbers (0 for teeth beyond the eighth of a quadrant).
    """
    centroids = np.asarray(centroids, np.float64)
    n = len(centroids)
    out = np.zeros(n, np.int32)
    if n == 0:
        return out
    x, y, s = _arch_frame(centroids)
    up = axes @ s
    height = (centroids - centroids.mean(0)) @ s
    if jaw == "upper":
        upper = np.ones(n, bool)
    elif jaw == "lower":
        upper = np.zeros(n, bool)
    else:
        upper = up < 0
        amb = np.abs(up) < 0.5
        if amb.any() and (~amb).any():
            # occlusal level: midway between the sure teeth of the two jaws
            sure_u = height[~amb & upper]
            sure_l = height[~amb & ~upper]
            level = 0.5 * (sure_u.min() + sure_l.max()) if sure_u.size and sure_l.size else 0.0
            upper[amb] = height[amb] > level
    for is_upper in (True, False):
        sel = np.flatnonzero(upper == is_upper)
        if sel.size == 0:
            continue
        p = centroids[sel] - centroids[sel].mean(0)
        u, v = p @ x, p @ y
        pos = _arch_positions(u, v)
        widths = UPPER_WIDTHS if is_upper else LOWER_WIDTHS
        exp_v = np.log(UPPER_VOLUMES if is_upper else LOWER_VOLUMES)
        centers = np.cumsum(widths) - widths / 2.0
        # slots along the arch from the patient's right molars to the left ones
        slot_pos = np.concatenate([centers[::-1], -centers])
        slot_logv = np.concatenate([exp_v[::-1], exp_v])
        slot_fdi = np.concatenate(
            [
                (10 if is_upper else 40) + np.arange(8, 0, -1),
                (20 if is_upper else 30) + np.arange(1, 9),
            ]
        )
        order = np.argsort(-pos)
        logv = np.log(np.maximum(volumes[sel[order]], 1.0))
        best = (np.inf, [0] * len(order))
        for scale in np.linspace(0.85, 1.2, 8):
            for shift in np.arange(-30.0, 30.01, 1.0):
                # the parabola's vertex is the likely midline: a shift costs (shift / 6 mm)²
                cst, slots = _align(
                    pos[order], logv, slot_pos * scale + shift, slot_logv + 3 * np.log(scale)
                )
                cst += (shift / 6.0) ** 2
                if cst < best[0]:
                    best = (cst, slots)
        for k, slot in enumerate(best[1]):
            out[sel[order[k]]] = slot_fdi[slot]
    return out
