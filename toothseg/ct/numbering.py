"""FDI numbers of CT teeth from the patient frame (RAS+ mm).

* Jaw: where the volume holds both jaws, the occlusal plane (:func:`occlusal_plane`, the
  plane of least tooth volume between them, tilted with the head) splits them: the teeth
  above it are upper teeth, and it is the arch plane. Otherwise the arches' plane is fitted
  to the tooth centroids (its normal is the principal axis of least variance, turned
  towards +S); teeth whose long axis points down (crown towards -S) are upper teeth, up
  are lower ones, and where the axes are ambiguous (within 30° of the plane) the tooth goes
  to the side of the occlusal level its centroid lies on.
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
from scipy import ndimage as ndi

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


def _valley(h: np.ndarray) -> tuple[float, float, float]:
    """The most prominent valley of the histogram of heights ``h`` (mm).

    The tooth volume per 0.5 mm of height, smoothed over 1 mm, has one peak per jaw (crowns
    and roots) and a valley where the crowns meet. Unerupted teeth above or below add
    shallower valleys, so the valley taken is the most prominent one (the lower of its two
    flanking peaks minus its own value), not the deepest nor the middle one.

    Returns
    -------
    level : float, the valley's height (mm)
    prominence : float, in points per bin
    strength : float, the prominence over the lower flanking peak (0: no valley, 1: empty)
    """
    bins = np.arange(h.min(), h.max() + 0.5, 0.5)
    if len(bins) < 9:
        return float(np.median(h)), 0.0, 0.0
    hist = ndi.gaussian_filter1d(np.histogram(h, bins)[0].astype(np.float64), 2.0)
    inner = np.arange(1, len(hist) - 1)
    minima = inner[(hist[inner] <= hist[inner - 1]) & (hist[inner] < hist[inner + 1])]
    if minima.size == 0:
        return float(np.median(h)), 0.0, 0.0
    peak = np.minimum(
        np.maximum.accumulate(hist)[minima], np.maximum.accumulate(hist[::-1])[::-1][minima]
    )
    prominence = peak - hist[minima]
    k = int(np.argmax(prominence))
    # the level: the middle of the valley's floor (the run of bins around the minimum that
    # stay within a quarter of the prominence of it), not the noisiest bin of a flat floor
    floor = hist < hist[minima[k]] + 0.25 * prominence[k]
    walls = np.flatnonzero(~floor)
    left = walls[walls < minima[k]]
    right = walls[walls > minima[k]]
    lo = (left[-1] + 1) if left.size else 0
    hi = (right[0] - 1) if right.size else len(hist) - 1
    level = 0.5 * (bins[lo] + bins[hi]) + 0.25  # bin centres
    return float(level), float(prominence[k]), float(prominence[k] / peak[k])


def _tilted(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(k, 3) unit normals tilted from +S by angles ``a`` about A and ``b`` about R (rad)."""
    n = np.stack([np.tan(a), np.tan(b), np.ones_like(a)], 1)
    result: np.ndarray = n / np.linalg.norm(n, axis=1, keepdims=True)
    return result


def occlusal_plane(
    points: np.ndarray,
    axes: np.ndarray | None = None,
    weights: np.ndarray | None = None,
    max_tilt_deg: float = 40.0,
    max_points: int = 60_000,
) -> tuple[np.ndarray, float, float]:
    """The occlusal plane of the teeth: the plane of least tooth volume between the jaws.

    A patient's head is often pitched or rolled in the scanner (by 18° in one of the real
    label maps), so the plane's normal is not taken to be the world S axis:

    * with the teeth's long axes given, it is their mean direction (the principal
      eigenvector of the sum of ``weights * a aᵀ``, blind to each axis' sense), once more
      without the axes more than 35° from it (buds and molars whose largest spread is not
      their long axis);
    * without them (a label map whose teeth are not told apart), the tilt, up to
      ``max_tilt_deg`` about each of the R and A axes, whose height histogram has the most
      prominent valley, on a 4° grid and then a 1° grid around the best.

    The level is the most prominent valley of the heights along the normal (:func:`_valley`).

    Parameters
    ----------
    points : (n, 3) float64 world RAS mm of the tooth voxels (a regular subsample is used).
    axes : (k, 3) float64 unit long axes of the teeth (either sense), optional.
    weights : (k,) float64 weights of the axes (the teeth's volumes), optional.
    max_tilt_deg : largest tilt searched without ``axes``.
    max_points : how many of the points are used.

    Returns
    -------
    normal : (3,) float64 unit normal, towards +S (the upper jaw)
    level : float, the plane is ``x @ normal == level`` (mm)
    strength : float, the valley's prominence over its lower flanking peak: 0.2-0.3 for a
        closed mouth, near 1 where the jaws are apart, near 0 where the volume holds one jaw.
    """
    pts = np.asarray(points, np.float64)
    if len(pts) == 0:
        return np.array([0.0, 0.0, 1.0]), 0.0, 0.0
    pts = pts[:: max(1, len(pts) // max_points)]
    if axes is not None and len(axes):
        ax = np.asarray(axes, np.float64).reshape(-1, 3)
        w = np.ones(len(ax)) if weights is None else np.asarray(weights, np.float64)
        use = np.ones(len(ax), bool)
        n = np.array([0.0, 0.0, 1.0])
        for _ in range(2):
            t = (ax[use] * w[use, None]).T @ ax[use]
            n = np.linalg.eigh(t)[1][:, 2]
            n = n if n[2] >= 0 else -n
            use = np.abs(ax @ n) > np.cos(np.deg2rad(35.0))
            if use.sum() < 2:
                break
        level, _, strength = _valley(pts @ n)
        return n, level, strength
    lim = np.deg2rad(max_tilt_deg)
    best = (-1.0, np.array([0.0, 0.0, 1.0]), 0.0, 0.0)
    ca = cb = 0.0
    for step, reach in ((np.deg2rad(4.0), lim), (np.deg2rad(1.0), np.deg2rad(4.0))):
        grid = np.arange(-reach, reach + 1e-9, step)
        a, b = (g.ravel() for g in np.meshgrid(ca + grid, cb + grid, indexing="ij"))
        keep = (np.abs(a) <= lim + 1e-9) & (np.abs(b) <= lim + 1e-9)
        a, b = a[keep], b[keep]
        for nn, ai, bi in zip(_tilted(a, b), a, b, strict=True):
            level, prom, strength = _valley(pts @ nn)
            if prom > best[0]:
                best, ca, cb = (prom, nn, level, strength), float(ai), float(bi)
    return best[1], best[2], best[3]


def _arch_frame(
    centroids: np.ndarray, normal: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R, A, S)-like orthonormal frame of the arch plane: x towards patient right, y anterior.

    The plane's normal is ``normal`` where given (the occlusal plane's), else the centroids'
    axis of least spread.
    """
    c = centroids - centroids.mean(0)
    if normal is not None:
        n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    elif len(centroids) >= 3:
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
    centroids: np.ndarray,
    axes: np.ndarray,
    volumes: np.ndarray,
    jaw: str = "both",
    occlusal: tuple[np.ndarray, float] | None = None,
) -> np.ndarray:
    """FDI number of every tooth.

    Parameters
    ----------
    centroids : (n, 3) float64 RAS mm
    axes : (n, 3) float64 unit long axes, apex -> crown
    volumes : (n,) float64 mm³
    jaw : ``"both"``, ``"upper"`` or ``"lower"``: with one jaw named, every tooth is given to it.
    occlusal : optional (normal (3,), level) of the occlusal plane between the jaws
        (:func:`occlusal_plane`): the teeth above it are the upper jaw, and it is the arch
        plane. Without it, the axes decide the jaws and the centroids give the plane.

    Returns
    -------
    (n,) int32 FDI numbers (0 for teeth beyond the eighth of a quadrant).
    """
    centroids = np.asarray(centroids, np.float64)
    n = len(centroids)
    out = np.zeros(n, np.int32)
    if n == 0:
        return out
    x, y, s = _arch_frame(centroids, None if occlusal is None else occlusal[0])
    up = axes @ s
    height = (centroids - centroids.mean(0)) @ s
    if jaw == "upper":
        upper = np.ones(n, bool)
    elif jaw == "lower":
        upper = np.zeros(n, bool)
    elif occlusal is not None:
        upper = centroids @ s > occlusal[1]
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
