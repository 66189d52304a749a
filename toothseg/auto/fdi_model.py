"""Learned tooth identity and ordered FDI assignment with confidences.

The width DP of :mod:`toothseg.auto.fdi` scores each numbering against a hand-tuned
table.  This module replaces its scores with a small learned classifier and keeps
the order along the arch exactly:

1. **Descriptors** (:func:`tooth_descriptors`), in millimetres in the canonical arch
   frame of :func:`toothseg.auto.fdi.occlusal_and_anterior` (so they do not depend on the
   pose or the mesh resolution): signed arc-length interval of each tooth along the
   arch (centre, mesio-distal width), bucco-lingual width, crown height, surface
   area, and the height of the cusps above the tooth's cervical ring.
2. **Context features** (:func:`context_features`) of every tooth *assuming* it lies
   on side ``sigma`` (``+1`` = ``+x`` of the frame, ``-1`` = ``-x``): its distance
   from the apex, its rank from the midline and the number of teeth distal of it,
   the widths summed from the midline, the widths of and gaps to two neighbours on
   each side, and its size relative to the scan's median tooth.
3. **Classifier** (:class:`ToothClassifier`): an MLP (numpy inference, weights in
   ``models/toothseg_fdi.npz``) giving ``P(class | features)`` over 9 classes:
   ``0`` = "not on this side", ``1..8`` = FDI position.  Trained by
   :mod:`toothseg.training.fdi_train` on the 120 labelled scans (patient folds).
4. **Ordered assignment** (:func:`ordered_assignment`).  Teeth sorted along the arch
   take 16 ordered labels ``(-x side 8..1, +x side 1..8)`` strictly increasing, or are
   dropped (fragments, extra instances).  The joint probability is the product of
   the per-tooth class probabilities over the ordered labellings; Viterbi gives the
   best labelling (the midline may fall anywhere, gaps are free), and a
   forward-backward pass the per-tooth marginals: ``fdi_confidence`` is the marginal
   of the chosen label, the runner-up is the next most probable label, and
   ``numbering_confidence`` is the probability of the whole chosen labelling.
   The label the width DP of :mod:`toothseg.auto.fdi` gives a tooth gets a bonus of
   ``ToothClassifier.dp_bonus`` in log-score (a product of the two experts); the
   classifier's logits are divided by ``ToothClassifier.temperature``; both are fitted
   jointly on held-out patients (NLL of the true numbers' ``fdi_confidence``).
   Client hints enter as priors: ``missing_teeth`` makes those labels (almost)
   impossible, ``dentition="mixed"`` makes positions 7 and 8 improbable (children's
   scans are numbered 1..6 in order, the deciduous molars as 4 and 5).
5. **Structured model** (:func:`chain_potentials`, :func:`chain_assignment`; used when
   the model file carries ``ToothClassifier.chain``, as the shipped one does).  The
   numbered teeth form a chain in arch order, a linear-chain CRF over the 16 ordered
   labels: each tooth scores ``z_sigma[p] + z_{-sigma}[0]`` from the same MLP (its logit
   of position ``p`` on its side plus its logit of "not on this side" on the other),
   each pair of consecutive numbered teeth scores a learned transition (a small MLP
   of :func:`pair_features` -- the free arch length between the crowns in mm, their
   widths -- over the number of labels skipped: a contact, one missing tooth, two,
   more; plus a learned table over the label pair), and the first / last label of the
   arch score learned start / end terms (how many teeth a side has).  Trained by the
   likelihood of the whole true numbering (:func:`toothseg.training.fdi_train.train_chain`),
   so a side that would fit one position shifted is scored as a whole.  Forward-backward
   over the kept teeth (fragments may still be dropped) gives the same confidences.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from toothseg.geometry.topology import face_areas

if TYPE_CHECKING:
    from toothseg.auto.fdi import ArchFrame

#: number of raw descriptors per tooth (:func:`tooth_descriptors`)
N_DESC = 7
#: classes of the classifier: 0 = not on this side, 1..8 = position
N_CLASS = 9
#: labels of the ordered assignment: (-x side, 8..1) then (+x side, 1..8)
N_LABEL = 16
#: probability weight of leaving an instance unnumbered: a fragment (surface area under
#: ``FRAGMENT_AREA`` of the scan's median tooth) or, much less likely, a whole tooth
DROP_PROB = 1e-2
DROP_PROB_TOOTH = 1e-9
FRAGMENT_AREA = 0.25
#: prior factor of a label excluded by a client hint (missing tooth, mixed dentition)
HINT_PROB = 1e-30
#: prior factor of positions 7, 8 under ``dentition="mixed"``
MIXED_MOLAR_PROB = 1e-3
#: default log-score bonus of the label the width DP of :mod:`toothseg.auto.fdi` gives a tooth
#: (a product of experts: the classifier's context features and the DP's width / gap
#: fit); each model file carries its own (``ToothClassifier.dp_bonus``), fitted with the
#: temperature on held-out folds, see benchmarks/results/fdi.md
WIDTH_DP_BONUS = 1.0
DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "models" / "toothseg_fdi.npz"


def label_side_pos(label: int) -> tuple[int, int]:
    """(sigma, position) of an ordered label 0..15."""
    return (-1, 8 - label) if label < 8 else (1, label - 7)


def side_pos_label(sigma: int, pos: int) -> int:
    """Ordered label 0..15 of (sigma, position)."""
    return 8 - pos if sigma < 0 else 7 + pos


# ----------------------------------------------------------------------------- descriptors


def tooth_descriptors(
    vertices: np.ndarray,
    faces: np.ndarray,
    instances: np.ndarray,
    frame: ArchFrame,
    ids: np.ndarray,
) -> np.ndarray:
    """Physical descriptors of every tooth instance in the arch frame.

    Parameters
    ----------
    vertices : (n, 3) float64
        Millimetres.
    faces : (m, 3) int64
    instances : (n,) int64
        0 = gum, tooth ids otherwise.
    frame : toothseg.auto.fdi.ArchFrame
    ids : (t,) int64
        The tooth ids, in the order of the rows returned.

    Returns
    -------
    (t, N_DESC) float64
        Columns: arc-length centre ``s`` (mm, signed, 0 at the apex, positive toward
        ``+x``), mesio-distal width, bucco-lingual width, crown height (2-98th
        percentile extent along the occlusal axis), sqrt of the surface area,
        cusp relief (95th percentile height minus the median height), and the
        lingual offset of the tooth centroid from the arch parabola (all mm).
    """
    from toothseg.auto.fdi import _arc_coordinates

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    inst = np.asarray(instances, np.int64)
    t = len(ids)
    out = np.zeros((t, N_DESC))
    if t == 0:
        return out
    lut = np.full(int(max(inst.max(), ids.max())) + 1, -1, np.int64)
    lut[ids] = np.arange(t)
    row = lut[inst]  # (n,) tooth row of each vertex, -1 = gum
    tv = row >= 0
    # centroid of the tooth's own surface (faces with all three vertices in the tooth,
    # area-weighted), so it does not depend on how densely the tooth is meshed
    fr = row[f]
    whole = (fr[:, 0] >= 0) & (fr[:, 0] == fr[:, 1]) & (fr[:, 1] == fr[:, 2])
    tri = v[f[whole]]
    fa = face_areas(v, f[whole])
    fw = fr[whole, 0]
    area = np.bincount(fw, weights=fa, minlength=t)
    fc = tri.mean(axis=1)
    cents = np.stack([np.bincount(fw, weights=fc[:, k] * fa, minlength=t) for k in range(3)], 1)
    cnt = np.bincount(row[tv], minlength=t).astype(np.float64)
    vsum = np.stack([np.bincount(row[tv], weights=v[tv, k], minlength=t) for k in range(3)], 1)
    vmean = vsum.astype(np.float64) / np.maximum(cnt, 1.0)[:, None]
    cents = np.where(area[:, None] > 0, cents / np.maximum(area, 1e-12)[:, None], vmean)
    s, tan = _arc_coordinates(frame, cents)
    # per-vertex coordinates in the tooth's local (tangent, bucco-lingual, occlusal) frame
    nrm = np.cross(frame.occlusal[None, :], tan)
    rel = v[tv] - cents[row[tv]]
    r = row[tv]
    a_t = np.einsum("ij,ij->i", rel, tan[r])
    a_n = np.einsum("ij,ij->i", rel, nrm[r])
    a_h = rel @ frame.occlusal
    order = np.lexsort((a_t, r))
    bounds = np.searchsorted(r[order], np.arange(t + 1))

    def pct(vals: np.ndarray, qs: list[float]) -> np.ndarray:
        # percentiles of vals per tooth, vectorised: sort within groups, index ranks
        o = np.lexsort((vals, r))
        sv = vals[o]
        lo, n = bounds[:-1], np.diff(bounds)
        res = []
        for q in qs:
            pos = lo + np.clip(np.round(q / 100.0 * (n - 1)).astype(np.int64), 0, None)
            res.append(np.where(n > 0, sv[np.minimum(pos, len(sv) - 1)], 0.0))
        return np.stack(res, 1)

    pt = pct(a_t, [2.0, 98.0])
    pn = pct(a_n, [2.0, 98.0])
    ph = pct(a_h, [2.0, 50.0, 95.0, 98.0])
    # lingual offset: centroid distance from the parabola, positive inside the arch
    a, b, c = frame.coeffs
    rc = cents - frame.centre
    x, y = rc @ frame.ex, rc @ frame.anterior
    off = (a * x * x + b * x + c) - y
    out[:, 0] = s
    out[:, 1] = pt[:, 1] - pt[:, 0]
    out[:, 2] = pn[:, 1] - pn[:, 0]
    out[:, 3] = ph[:, 3] - ph[:, 0]
    out[:, 4] = np.sqrt(area)
    out[:, 5] = ph[:, 2] - ph[:, 1]
    out[:, 6] = off
    return out


# ----------------------------------------------------------------------------- context

#: names of the context features (:func:`context_features`), for the model card
FEATURE_NAMES: tuple[str, ...] = (
    "upper",
    "d_apex",
    "width",
    "bl",
    "height",
    "sqrt_area",
    "relief",
    "lingual",
    "rank",
    "n_distal",
    "n_side",
    "n_other",
    "cum_width",
    "rel_width",
    "rel_bl",
    "rel_area",
    "m1_width",
    "m1_gap",
    "m1_bl",
    "m2_width",
    "m2_gap",
    "d1_width",
    "d1_gap",
    "d1_bl",
    "d2_width",
    "d2_gap",
    "m1_exists",
    "d1_exists",
    "median_width",
    "m1_height",
    "d1_height",
    "m1_relief",
    "d1_relief",
    "n_molar_side",
    "molar_rank",
    *(f"side_w{k}" for k in range(1, 9)),
    *(f"side_h{k}" for k in range(1, 9)),
    *(f"other_w{k}" for k in range(1, 9)),
)
#: mesio-distal width (mm) above which a tooth counts as molar-shaped (a context feature)
MOLAR_WIDTH = 8.8


def context_features(desc: np.ndarray, sigma: int, upper: bool) -> np.ndarray:
    """Features of every tooth of one scan, assuming it lies on side ``sigma``.

    Parameters
    ----------
    desc : (t, N_DESC) float64
        From :func:`tooth_descriptors` (rows in any order).
    sigma : {+1, -1}
        Side: ``+1`` = positive arc length is distal.
    upper : bool
        The jaw.

    Returns
    -------
    (t, len(FEATURE_NAMES)) float64
        Millimetres for lengths; neighbours are the teeth next along the arch in the
        mesial (toward the midline) and distal directions of side ``sigma``.
    """
    t = len(desc)
    nf = len(FEATURE_NAMES)
    if t == 0:
        return np.zeros((0, nf))
    d = sigma * desc[:, 0]  # distance from the apex along side sigma (negative: other side)
    w, bl, h, sa, rl, ling = (desc[:, k] for k in range(1, 7))
    order = np.argsort(d, kind="stable")
    rankpos = np.empty(t, np.int64)
    rankpos[order] = np.arange(t)
    ds, ws, bls = d[order], w[order], bl[order]
    lo, hi = ds - ws / 2, ds + ws / 2
    on_side = ds > 0
    n_side = int(on_side.sum())
    first = t - n_side  # index in sorted order of the first tooth on side sigma
    rank = np.arange(t) - first + 1  # 1 = the most mesial tooth of the side, <= 0 across
    n_distal = t - 1 - np.arange(t)
    cw = np.cumsum(np.where(on_side, ws, 0.0)) - np.where(on_side, ws / 2, 0.0)
    medw = float(np.median(w))
    medbl = float(np.median(bl))
    meda = float(np.median(sa))

    def nb(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        j = np.arange(t) + k
        ok = (j >= 0) & (j < t)
        jj = np.clip(j, 0, t - 1)
        gap = np.where(k < 0, lo - hi[jj], lo[jj] - hi)
        return np.where(ok, ws[jj], 0.0), np.where(ok, gap, 0.0), np.where(ok, bls[jj], 0.0), ok

    hs, rls = h[order], rl[order]

    def nb_val(vals: np.ndarray, k: int) -> np.ndarray:
        j = np.arange(t) + k
        ok = (j >= 0) & (j < t)
        return np.where(ok, vals[np.clip(j, 0, t - 1)], 0.0)

    molar = on_side & (ws > MOLAR_WIDTH)
    n_molar = int(molar.sum())
    first_molar = int(np.argmax(molar)) if n_molar else -1
    molar_rank = (np.arange(t) - first_molar) if n_molar else np.full(t, -9)
    # the whole side as a profile from the midline (rank 1..8) and the other side's widths
    side_w, side_h, other_w = np.zeros(8), np.zeros(8), np.zeros(8)
    ks = np.arange(first, min(t, first + 8))
    side_w[: len(ks)] = ws[ks]
    side_h[: len(ks)] = hs[ks]
    ko = np.arange(first - 1, max(-1, first - 9), -1)  # other side, from the midline outward
    other_w[: len(ko)] = ws[ko]
    m1w, m1g, m1b, m1o = nb(-1)
    m2w, m2g, _, _ = nb(-2)
    d1w, d1g, d1b, d1o = nb(1)
    d2w, d2g, _, _ = nb(2)
    f = np.stack(
        [
            np.full(t, 1.0 if upper else 0.0),
            ds,
            ws,
            bls,
            h[order],
            sa[order],
            rl[order],
            ling[order],
            rank.astype(float),
            n_distal.astype(float),
            np.full(t, float(n_side)),
            np.full(t, float(t - n_side)),
            cw,
            ws / medw,
            bls / medbl,
            sa[order] / meda,
            m1w,
            m1g,
            m1b,
            m2w,
            m2g,
            d1w,
            d1g,
            d1b,
            d2w,
            d2g,
            m1o.astype(float),
            d1o.astype(float),
            np.full(t, medw),
            nb_val(hs, -1),
            nb_val(hs, 1),
            nb_val(rls, -1),
            nb_val(rls, 1),
            np.full(t, float(n_molar)),
            molar_rank.astype(float),
        ],
        axis=1,
    )
    f = np.concatenate([f, np.tile(np.concatenate([side_w, side_h, other_w]), (t, 1))], axis=1)
    return f[rankpos]


# ----------------------------------------------------------------------------- classifier


@dataclass
class ToothClassifier:
    """A small MLP over :func:`context_features`, numpy inference.

    Attributes
    ----------
    mean, std : (F,) float64
        Feature standardisation.
    weights : list of (in, out) float64 arrays
    biases : list of (out,) float64 arrays
    temperature : float
        Logit temperature fitted on held-out folds (calibration).
    dp_bonus : float
        Log-score bonus of the width DP's label, fitted with the temperature.
    meta : dict
    """

    mean: np.ndarray
    std: np.ndarray
    weights: list[np.ndarray]
    biases: list[np.ndarray]
    temperature: float = 1.0
    meta: dict[str, str] = field(default_factory=dict)
    dp_bonus: float = 0.0
    chain: ChainModel | None = None

    def logits(self, feats: np.ndarray) -> np.ndarray:
        """Raw class scores (before the temperature).

        Parameters
        ----------
        feats : (t, F) float64

        Returns
        -------
        (t, N_CLASS) float64
        """
        x: np.ndarray = (np.asarray(feats, np.float64) - self.mean) / self.std
        for k, (wm, bv) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = x @ wm + bv
            if k < len(self.weights) - 1:
                x = np.maximum(x, 0.0)
        return x

    def log_proba(self, feats: np.ndarray) -> np.ndarray:
        """Log class probabilities.

        Parameters
        ----------
        feats : (t, F) float64

        Returns
        -------
        (t, N_CLASS) float64
        """
        x = self.logits(feats) / self.temperature
        x = x - x.max(axis=1, keepdims=True)
        result: np.ndarray = x - np.log(np.exp(x).sum(axis=1, keepdims=True))
        return result

    def save(self, path: str | Path) -> None:
        """Write the weights as ``.npz``."""
        arrs: dict[str, Any] = {
            "mean": self.mean,
            "std": self.std,
            "temperature": np.array(self.temperature),
            "dp_bonus": np.array(self.dp_bonus),
        }
        for k, (wm, bv) in enumerate(zip(self.weights, self.biases, strict=True)):
            arrs[f"w{k}"] = wm
            arrs[f"b{k}"] = bv
        arrs["feature_names"] = np.array(FEATURE_NAMES)
        if self.chain is not None:
            ch = self.chain
            arrs.update(
                pair_feature_names=np.array(PAIR_FEATURE_NAMES),
                pair_mean=ch.mean,
                pair_std=ch.std,
                pair_table=ch.table,
                pair_start=ch.start,
                pair_end=ch.end,
            )
            for k, (wm, bv) in enumerate(zip(ch.weights, ch.biases, strict=True)):
                arrs[f"pw{k}"] = wm
                arrs[f"pb{k}"] = bv
        arrs["meta"] = np.array([f"{k}={v}" for k, v in self.meta.items()])
        np.savez_compressed(path, **arrs)

    @classmethod
    def load(cls, path: str | Path) -> ToothClassifier:
        """Read weights written by :meth:`save`.

        Raises
        ------
        toothseg.errors.ModelError
            Missing file or features that do not match this code.
        """
        from toothseg.errors import ModelError

        try:
            z = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise ModelError(f"cannot read the FDI model {path}: {exc}") from exc
        names = tuple(str(s) for s in z["feature_names"])
        if names != FEATURE_NAMES:
            raise ModelError(f"FDI model {path} was trained on other features ({len(names)})")
        nl = sum(1 for k in z.files if k.startswith("w"))
        meta = dict(str(s).split("=", 1) for s in z["meta"]) if "meta" in z.files else {}
        chain = None
        if "pair_feature_names" in z.files:
            pnames = tuple(str(s) for s in z["pair_feature_names"])
            if pnames != PAIR_FEATURE_NAMES:
                raise ModelError(
                    f"FDI model {path} was trained on other pair features ({len(pnames)})"
                )
            npl = sum(1 for k in z.files if k.startswith("pw"))
            chain = ChainModel(
                z["pair_mean"],
                z["pair_std"],
                [z[f"pw{k}"] for k in range(npl)],
                [z[f"pb{k}"] for k in range(npl)],
                z["pair_table"],
                z["pair_start"],
                z["pair_end"],
            )
        return cls(
            z["mean"],
            z["std"],
            [z[f"w{k}"] for k in range(nl)],
            [z[f"b{k}"] for k in range(nl)],
            float(z["temperature"]),
            meta,
            float(z["dp_bonus"]) if "dp_bonus" in z.files else 0.0,
            chain,
        )


_DEFAULT: ToothClassifier | None = None


def default_classifier() -> ToothClassifier | None:
    """The shipped classifier (``models/toothseg_fdi.npz``), or None when not installed."""
    global _DEFAULT
    if _DEFAULT is None:
        try:
            from toothseg_models import FDI_MODEL_PATH as p  # installed layout
        except ImportError:
            p = DEFAULT_MODEL
        if not Path(p).is_file():
            return None
        _DEFAULT = ToothClassifier.load(p)
    return _DEFAULT


def label_log_probs(desc: np.ndarray, upper: bool, clf: ToothClassifier) -> np.ndarray:
    """Log-probability of each tooth for each of the 16 ordered labels.

    Parameters
    ----------
    desc : (t, N_DESC) float64
    upper : bool
    clf : ToothClassifier

    Returns
    -------
    (t, N_LABEL) float64
        Column ``side_pos_label(sigma, p)`` = ``log P(class p | features on side sigma)``.
    """
    out = np.full((len(desc), N_LABEL), -np.inf)
    for sigma in (1, -1):
        lp = clf.log_proba(context_features(desc, sigma, upper))
        for p in range(1, 9):
            out[:, side_pos_label(sigma, p)] = lp[:, p]
    return out


# ----------------------------------------------------------------------------- assignment


@dataclass
class Assignment:
    """Result of :func:`ordered_assignment` for teeth in arch order.

    Attributes
    ----------
    labels : (t,) int64
        Ordered label 0..15 per tooth, -1 = dropped.
    confidence : (t,) float64
        Marginal probability of the chosen label (of being dropped, for a dropped tooth).
    runner_up : (t,) int64
        Most probable other label (-1 = dropped / none).
    marginals : (t, N_LABEL + 1) float64
        Per-tooth marginals; the last column is "dropped".
    joint : float
        Probability of the whole chosen labelling.
    """

    labels: np.ndarray
    confidence: np.ndarray
    runner_up: np.ndarray
    marginals: np.ndarray
    joint: float


def drop_probs(desc: np.ndarray) -> np.ndarray:
    """Per tooth (rows of :func:`tooth_descriptors`): the weight of leaving it unnumbered.

    Returns
    -------
    (t,) float64
        ``DROP_PROB`` for fragments (area < ``FRAGMENT_AREA`` x the median tooth's),
        ``DROP_PROB_TOOTH`` otherwise.
    """
    if len(desc) == 0:
        return np.zeros(0)
    area = desc[:, 4] ** 2
    return np.where(area < FRAGMENT_AREA * np.median(area), DROP_PROB, DROP_PROB_TOOTH)


def ordered_assignment(
    logp: np.ndarray, prior: np.ndarray | None = None, drop_prob: float | np.ndarray = DROP_PROB
) -> Assignment:
    """Best order-preserving labelling, marginals and joint probability.

    Parameters
    ----------
    logp : (t, N_LABEL) float64
        Log-probabilities of the teeth **in arch order** (increasing arc length).
    prior : (N_LABEL,) float64, optional
        Log prior added to every tooth's label scores (client hints).
    drop_prob : float or (t,) float64
        Probability weight of leaving a tooth unnumbered (per tooth, in arch order).

    Returns
    -------
    Assignment
    """
    t = len(logp)
    nl = N_LABEL
    if t == 0:
        e = np.zeros(0)
        return Assignment(e.astype(np.int64), e, e.astype(np.int64), np.zeros((0, nl + 1)), 1.0)
    u = np.asarray(logp, np.float64) + (0.0 if prior is None else prior[None, :])
    ldv = np.broadcast_to(np.log(np.asarray(drop_prob, np.float64)), (t,))
    # state m = highest label used so far, index 0 = none, m+1 = label m
    ns = nl + 1
    # allowed[m_prev, L]: label L may follow state m_prev
    allowed = np.arange(nl)[None, :] > (np.arange(ns)[:, None] - 1)
    neg = -np.inf

    def lse(a: np.ndarray, axis: int) -> np.ndarray:
        mx = np.max(a, axis=axis, keepdims=True)
        mx = np.where(np.isfinite(mx), mx, 0.0)
        with np.errstate(divide="ignore"):
            result: np.ndarray = np.squeeze(mx, axis) + np.log(np.sum(np.exp(a - mx), axis=axis))
            return result

    alpha = np.full((t + 1, ns), neg)
    alpha[0, 0] = 0.0
    vit = np.full((t + 1, ns), neg)
    vit[0, 0] = 0.0
    back = np.zeros((t, ns), np.int64)
    for i in range(t):
        take = np.where(allowed, alpha[i][:, None] + u[i][None, :], neg)  # (ns, nl)
        a_new = np.full(ns, neg)
        a_new[1:] = lse(take, 0)
        alpha[i + 1] = np.logaddexp(a_new, alpha[i] + ldv[i])
        vt = np.where(allowed, vit[i][:, None] + u[i][None, :], neg)
        best_prev = np.argmax(vt, axis=0)
        v_take = vt[best_prev, np.arange(nl)]
        v_drop = vit[i] + ldv[i]
        vit[i + 1] = v_drop
        back[i] = np.arange(ns)  # drop keeps the state
        better = v_take > v_drop[1:]
        vit[i + 1, 1:] = np.where(better, v_take, v_drop[1:])
        back[i, 1:] = np.where(better, best_prev, np.arange(1, ns))
    beta = np.full((t + 1, ns), neg)
    beta[t] = 0.0
    for i in range(t - 1, -1, -1):
        take = np.where(allowed, u[i][None, :] + beta[i + 1][1:][None, :], neg)
        beta[i] = np.logaddexp(lse(take, 1), ldv[i] + beta[i + 1])
    logz = float(lse(alpha[t], 0))
    marg = np.zeros((t, nl + 1))
    for i in range(t):
        take = np.where(allowed, alpha[i][:, None] + u[i][None, :], neg)
        marg[i, :nl] = np.exp(lse(take, 0) + beta[i + 1][1:] - logz)
        marg[i, nl] = np.exp(lse(alpha[i] + ldv[i] + beta[i + 1], 0) - logz)
    # Viterbi backtrack
    s = int(np.argmax(vit[t]))
    best = float(vit[t, s])
    labels = np.full(t, -1, np.int64)
    for i in range(t - 1, -1, -1):
        prev = int(back[i, s])
        labels[i] = s - 1 if prev != s else -1
        s = prev
    conf = np.where(labels >= 0, marg[np.arange(t), np.where(labels >= 0, labels, nl)], marg[:, nl])
    m2 = marg.copy()
    m2[np.arange(t), np.where(labels >= 0, labels, nl)] = -1.0
    ru = np.argmax(m2, axis=1)
    runner = np.where(ru == nl, -1, ru)
    return Assignment(
        labels, np.clip(conf, 0.0, 1.0), runner.astype(np.int64), marg, float(np.exp(best - logz))
    )


def hint_prior(missing_positions: set[tuple[int, int]], dentition: str | None) -> np.ndarray:
    """Log prior over the 16 labels from client hints.

    Parameters
    ----------
    missing_positions : set of (sigma, position)
        Labels the client says are absent.
    dentition : {"permanent", "mixed", None}

    Returns
    -------
    (N_LABEL,) float64
    """
    pr = np.zeros(N_LABEL)
    for sg, p in missing_positions:
        pr[side_pos_label(sg, p)] += np.log(HINT_PROB)
    if dentition == "mixed":
        for sg in (1, -1):
            for p in (7, 8):
                pr[side_pos_label(sg, p)] += np.log(MIXED_MOLAR_PROB)
    return pr


# ----------------------------------------------------------------------- structured (chain) model

#: names of the pair features (:func:`pair_features`) of two teeth ``a`` before ``b`` in arch order
PAIR_FEATURE_NAMES: tuple[str, ...] = (
    "upper",
    "gap",
    "centre_dist",
    "width_sum",
    "width_absdiff",
    "bl_sum",
    "rel_gap",
    "rel_dist",
    "mid_abs_s",
    "median_width",
)
#: skip categories of a transition: number of ordered labels skipped between two
#: consecutive numbered teeth, 0 (contact), 1 (one missing tooth), 2, and >= 3
N_SKIP = 4


def pair_features(desc: np.ndarray, upper: bool) -> np.ndarray:
    """Features of every ordered pair of teeth (``a`` before ``b`` along the arch).

    Parameters
    ----------
    desc : (t, N_DESC) float64
        From :func:`tooth_descriptors`, rows **in arch order** (increasing arc length).
    upper : bool
        The jaw.

    Returns
    -------
    (t, t, len(PAIR_FEATURE_NAMES)) float64
        Row ``[a, b]`` (meaningful for ``a < b``): the free arch length between the two
        crowns (mm, negative = overlap), the centre distance, the sum and absolute
        difference of the mesio-distal widths, the sum of the bucco-lingual widths, the
        gap and the centre distance over the scan's median width, the distance of the
        pair's midpoint from the apex, the median width.  Symmetric under the mirror
        image (reversing the arch), so one transition model serves both sides.
    """
    t = len(desc)
    nf = len(PAIR_FEATURE_NAMES)
    if t == 0:
        return np.zeros((0, 0, nf))
    s, w, bl = desc[:, 0], desc[:, 1], desc[:, 2]
    medw = float(np.median(w))
    lo, hi = s - w / 2, s + w / 2
    gap = lo[None, :] - hi[:, None]
    dist = s[None, :] - s[:, None]
    out = np.stack(
        [
            np.full((t, t), 1.0 if upper else 0.0),
            gap,
            dist,
            w[:, None] + w[None, :],
            np.abs(w[:, None] - w[None, :]),
            bl[:, None] + bl[None, :],
            gap / medw,
            dist / medw,
            np.abs(s[:, None] + s[None, :]) / 2,
            np.full((t, t), medw),
        ],
        axis=-1,
    )
    return out


def skip_category(n_label: int = N_LABEL) -> np.ndarray:
    """(n_label, n_label) int64: skip category of label ``L`` followed by ``L2`` (-1 if not
    ``L < L2``).
    """
    d = np.arange(n_label)[None, :] - np.arange(n_label)[:, None] - 1
    return np.where(d >= 0, np.minimum(d, N_SKIP - 1), -1)


@dataclass
class ChainModel:
    """Transition terms of the structured model (a linear-chain CRF over the ordered labels).

    Attributes
    ----------
    mean, std : (P,) float64
        Standardisation of :func:`pair_features`.
    weights, biases : lists of float64 arrays
        MLP from the pair features to ``N_SKIP`` skip-category scores.
    table : (N_LABEL, N_LABEL) float64
        Score of label ``L`` followed by ``L2`` (``L < L2``), whatever the geometry.
    start, end : (N_LABEL,) float64
        Score of the first / last numbered tooth's label (how many teeth a side has).
    """

    mean: np.ndarray
    std: np.ndarray
    weights: list[np.ndarray]
    biases: list[np.ndarray]
    table: np.ndarray
    start: np.ndarray
    end: np.ndarray

    def skip_scores(self, pf: np.ndarray) -> np.ndarray:
        """(..., P) pair features -> (..., N_SKIP) skip-category scores."""
        x: np.ndarray = (np.asarray(pf, np.float64) - self.mean) / self.std
        for k, (wm, bv) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = x @ wm + bv
            if k < len(self.weights) - 1:
                x = np.maximum(x, 0.0)
        return x

    def pair_scores(self, desc: np.ndarray, upper: bool) -> np.ndarray:
        """(t, t, N_LABEL, N_LABEL) transition scores of teeth in arch order (-inf where
        ``L >= L2``).
        """
        t = len(desc)
        sk = self.skip_scores(pair_features(desc, upper))  # (t, t, N_SKIP)
        cat = skip_category()
        out = np.where(cat >= 0, np.take(sk, np.maximum(cat, 0), axis=-1) + self.table, -np.inf)
        return out.reshape(t, t, N_LABEL, N_LABEL)


def chain_potentials(
    desc: np.ndarray, upper: bool, clf: ToothClassifier
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Unary, pair, start and end scores of the structured model, teeth **in arch order**.

    Parameters
    ----------
    desc : (t, N_DESC) float64
        Rows in arch order.
    upper : bool
    clf : ToothClassifier
        With ``clf.chain`` set.

    Returns
    -------
    unary : (t, N_LABEL) float64
        ``z_sigma[p] + z_{-sigma}[0]``: the tooth's logit of position ``p`` on side
        ``sigma`` plus its logit of "not on this side" on the other side, log-normalised
        over the 16 labels per tooth, then divided by the temperature.
    pair : (t, t, N_LABEL, N_LABEL) float64
    start, end : (N_LABEL,) float64
        All divided by ``clf.temperature``.
    """
    ch = clf.chain
    if ch is None:
        raise ValueError("chain_potentials needs a structured classifier (clf.chain)")
    z = {sg: clf.logits(context_features(desc, sg, upper)) for sg in (1, -1)}
    un = np.zeros((len(desc), N_LABEL))
    for sg in (1, -1):
        for p in range(1, 9):
            un[:, side_pos_label(sg, p)] = z[sg][:, p] + z[-sg][:, 0]
    temp = clf.temperature
    # per-tooth log-normalised (a constant per tooth: the chain's distribution over
    # numberings that keep every tooth is unchanged), so that leaving a tooth unnumbered
    # (weight DROP_PROB for a fragment) is weighed against label probabilities; then
    # everything is divided by the temperature (see chain_drop_probs)
    un = un - _lse(un, 1)[:, None]
    return un / temp, ch.pair_scores(desc, upper) / temp, ch.start / temp, ch.end / temp


def chain_drop_probs(desc: np.ndarray, clf: ToothClassifier) -> np.ndarray:
    """:func:`drop_probs` at the classifier's temperature, for :func:`chain_assignment`.

    The potentials of :func:`chain_potentials` are divided by the temperature, so the
    weight of leaving a fragment unnumbered is too (``DROP_PROB ** (1 / T)``), as at
    ``T = 1``.  A whole tooth keeps ``DROP_PROB_TOOTH`` on the tempered scale: it should
    practically never be dropped, and the temperature (fitted > 1, the per-tooth scores
    are overconfident) would otherwise make dropping it ``T`` times cheaper (with a
    ``missing_teeth`` hint that leaves no room for it, 091_L lost a tooth that way).

    Returns
    -------
    (t,) float64
    """
    d = drop_probs(desc)
    return np.where(d == DROP_PROB, DROP_PROB ** (1.0 / clf.temperature), d)


def _lse(a: np.ndarray, axis: int) -> np.ndarray:
    mx = np.max(a, axis=axis, keepdims=True)
    mx = np.where(np.isfinite(mx), mx, 0.0)
    with np.errstate(divide="ignore"):
        out: np.ndarray = np.squeeze(mx, axis) + np.log(np.sum(np.exp(a - mx), axis=axis))
    return out


def chain_assignment(
    unary: np.ndarray,
    pair: np.ndarray,
    start: np.ndarray,
    end: np.ndarray,
    prior: np.ndarray | None = None,
    drop_prob: float | np.ndarray = DROP_PROB,
) -> Assignment:
    """Best order-preserving labelling under a chain model with transitions, marginals, joint.

    The numbered teeth form a chain in arch order; tooth ``i`` numbered ``L`` scores
    ``unary[i, L]``, consecutive numbered teeth ``j < i`` score ``pair[j, i, L', L]``
    (teeth between them are dropped, each at ``log drop_prob``), the first and the last
    numbered tooth score ``start[L]`` / ``end[L]``.

    Parameters
    ----------
    unary : (t, N_LABEL) float64
        Scores of the teeth in arch order.
    pair : (t, t, N_LABEL, N_LABEL) float64
        ``-inf`` where ``L' >= L`` (order).
    start, end : (N_LABEL,) float64
    prior : (N_LABEL,) float64, optional
        Log prior added to every tooth's unary (client hints).
    drop_prob : float or (t,) float64
        Weight of leaving a tooth unnumbered.

    Returns
    -------
    Assignment
    """
    t = len(unary)
    nl = N_LABEL
    if t == 0:
        e = np.zeros(0)
        return Assignment(e.astype(np.int64), e, e.astype(np.int64), np.zeros((0, nl + 1)), 1.0)
    u = np.asarray(unary, np.float64) + (0.0 if prior is None else prior[None, :])
    ldv = np.broadcast_to(np.log(np.asarray(drop_prob, np.float64)), (t,)).astype(np.float64)
    cd = np.concatenate([[0.0], np.cumsum(ldv)])  # dropped-run sums: cd[b] - cd[a] = drops a..b-1
    neg = -np.inf
    alpha = np.full((t, nl), neg)
    vit = np.full((t, nl), neg)
    back_j = np.full((t, nl), -1, np.int64)
    back_l = np.full((t, nl), -1, np.int64)
    for i in range(t):
        first = cd[i] + start  # all teeth before i dropped
        if i:
            js = np.arange(i)
            tr = (
                alpha[:i, :, None] + pair[:i, i] + (cd[i] - cd[js + 1])[:, None, None]
            )  # (i, L', L)
            a_prev = _lse(tr.reshape(i * nl, nl), 0)
            vt = vit[:i, :, None] + pair[:i, i] + (cd[i] - cd[js + 1])[:, None, None]
            flat = vt.reshape(i * nl, nl)
            arg = np.argmax(flat, axis=0)
            v_prev = flat[arg, np.arange(nl)]
        else:
            a_prev = np.full(nl, neg)
            v_prev = np.full(nl, neg)
            arg = np.zeros(nl, np.int64)
        alpha[i] = u[i] + np.logaddexp(first, a_prev)
        better = v_prev > first
        vit[i] = u[i] + np.where(better, v_prev, first)
        back_j[i] = np.where(better, arg // nl, -1)
        back_l[i] = np.where(better, arg % nl, -1)
    tail = end[None, :] + (cd[t] - cd[1:])[:, None]  # (t, L): teeth after i dropped
    logz = float(np.logaddexp(cd[t], _lse((alpha + tail).ravel(), 0)))
    beta = np.full((t, nl), neg)
    for i in range(t - 1, -1, -1):
        ks = np.arange(i + 1, t)
        if ks.size:
            nxt = (
                pair[i, ks] + (u[ks] + beta[ks] + (cd[ks] - cd[i + 1])[:, None])[:, None, :]
            )  # (k, L, L'')
            b_next = _lse(np.moveaxis(nxt, 1, 0).reshape(nl, -1), 1)
        else:
            b_next = np.full(nl, neg)
        beta[i] = np.logaddexp(tail[i], b_next)
    keep = np.exp(alpha + beta - logz)
    marg = np.zeros((t, nl + 1))
    marg[:, :nl] = keep
    marg[:, nl] = np.clip(1.0 - keep.sum(1), 0.0, 1.0)
    # Viterbi backtrack
    fin = vit + tail
    i0, l0 = np.unravel_index(int(np.argmax(fin)), fin.shape)
    i, lab = int(i0), int(l0)
    best = float(fin[i, lab])
    labels = np.full(t, -1, np.int64)
    if cd[t] >= best:
        best = float(cd[t])
    else:
        while i >= 0:
            labels[i] = lab
            i, lab = int(back_j[i, lab]), int(back_l[i, lab])
    conf = np.where(labels >= 0, marg[np.arange(t), np.where(labels >= 0, labels, nl)], marg[:, nl])
    m2 = marg.copy()
    m2[np.arange(t), np.where(labels >= 0, labels, nl)] = -1.0
    ru = np.argmax(m2, axis=1)
    runner = np.where(ru == nl, -1, ru)
    return Assignment(
        labels, np.clip(conf, 0.0, 1.0), runner.astype(np.int64), marg, float(np.exp(best - logz))
    )
