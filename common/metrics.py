"""Run metrics (docs/protocol.md, section "Metrics"). Pure numpy; every result is JSON-safe (None, never NaN).

Conventions: pixel errors are Euclidean px distances; feature vectors are flattened keypoints
``[x0, y0, x1, y1, ...]``; ``e = p − p*``; times in seconds; percentages in 0..100.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

REPORTED_FAILURE_PX = 10.0
STAGE_ORDER = ("capture", "camera", "inpaint", "detect", "track", "servo")


class MetricsInputError(ValueError):
    """Inputs with the wrong shape or type for a metric."""


def _f(x: float | np.floating | None) -> float | None:
    """A float, or None when missing or not finite (JSON has no NaN)."""
    if x is None:
        return None
    x = float(x)
    return x if np.isfinite(x) else None


def _pct(num: int, den: int) -> float | None:
    return 100.0 * num / den if den else None


# --------------------------------------------------------------------------------------------- keypoints

def keypoint_metrics(pred: np.ndarray, reported: np.ndarray, ref: np.ndarray,
                     expected: np.ndarray | None = None) -> dict[str, float | None]:
    """Keypoint accuracy against a reference.

    With d_tk = ‖pred_tk − ref_tk‖ (px) per frame t and keypoint k, E the expected keypoints (``expected``,
    default: every keypoint whose reference is finite) and R ⊆ E the reported ones:

    * ``mean_px`` = mean_{R} d,  ``rmse_px`` = sqrt(mean_{R} d²)  (reported keypoints only);
    * ``failure_pct`` = 100·|{E : not reported or d > 10 px}| / |E|;
    * ``detection_pct`` = 100·|R| / |E|;
    * ``within5_pct``, ``within10_pct`` = 100·|{R : d ≤ X}| / |E|  (so failure = 100 − within10).

    Shapes: ``pred``, ``ref`` (T, K, 2); ``reported``, ``expected`` (T, K) bool. Unreported predictions
    may be NaN.
    """
    pred = np.asarray(pred, np.float64)
    ref = np.asarray(ref, np.float64)
    reported = np.asarray(reported, bool)
    if pred.ndim != 3 or pred.shape[-1] != 2 or ref.shape != pred.shape or reported.shape != pred.shape[:2]:
        raise MetricsInputError(f"pred {pred.shape}, ref {ref.shape} must be (T, K, 2) and reported "
                                f"{reported.shape} (T, K)")
    exp = np.isfinite(ref).all(-1)
    if expected is not None:
        expected = np.asarray(expected, bool)
        if expected.shape != reported.shape:
            raise MetricsInputError(f"expected {expected.shape} must match reported {reported.shape}")
        exp &= expected
    rep = reported & exp & np.isfinite(pred).all(-1)
    d = np.full(reported.shape, np.inf)
    d[rep] = np.linalg.norm(pred[rep] - ref[rep], axis=-1)
    n_exp, dr = int(exp.sum()), d[rep]
    return {
        "mean_px": _f(dr.mean()) if dr.size else None,
        "rmse_px": _f(np.sqrt((dr ** 2).mean())) if dr.size else None,
        "failure_pct": _pct(int((exp & ~(d <= REPORTED_FAILURE_PX)).sum()), n_exp),
        "detection_pct": _pct(int(rep.sum()), n_exp),
        "within5_pct": _pct(int((dr <= 5.0).sum()), n_exp),
        "within10_pct": _pct(int((dr <= 10.0).sum()), n_exp),
    }


# --------------------------------------------------------------------------------------------- control

def _first_crossing(t: np.ndarray, y: np.ndarray, level: float) -> float | None:
    """Earliest time y reaches ``level`` (linear interpolation between the samples around it)."""
    idx = np.flatnonzero(y >= level)
    if idx.size == 0:
        return None
    i = int(idx[0])
    if i == 0:
        return float(t[0])
    return float(t[i - 1] + (level - y[i - 1]) / (y[i] - y[i - 1]) * (t[i] - t[i - 1]))


def _step_metrics(t: np.ndarray, e: np.ndarray, converge_px: float) -> dict[str, float | None]:
    norm = np.linalg.norm(e, axis=1)
    n0 = float(norm[0])
    out: dict[str, float | None] = {"rise_s": None, "settling_s": None, "overshoot_pct": None}
    if not n0 > 0:
        return out
    # rise: t(y ≥ 0.9) − t(y ≥ 0.1), y = 1 − ‖e‖/‖e(0)‖
    y = 1.0 - norm / n0
    t10, t90 = _first_crossing(t, y, 0.1), _first_crossing(t, y, 0.9)
    if t10 is not None and t90 is not None:
        out["rise_s"] = t90 - t10
    # settling: earliest t after which ‖e‖ ≤ band for good
    band = max(0.05 * n0, float(converge_px))
    outside = np.flatnonzero(norm > band)
    if outside.size == 0:
        out["settling_s"] = 0.0
    elif outside[-1] < len(norm) - 1:
        i = int(outside[-1])
        tc = t[i] + (norm[i] - band) / (norm[i] - norm[i + 1]) * (t[i + 1] - t[i])
        out["settling_s"] = float(tc - t[0])
    # overshoot over coordinates with a step |Δj| > 10 px, Δ = −e(0), s_j(t) − s_j(0) = e_j(t) − e_j(0)
    delta = -e[0]
    big = np.abs(delta) > 10.0
    if big.any():
        ratio = ((e[:, big] - e[0, big]) / delta[big]).max(axis=0)
        out["overshoot_pct"] = float(np.mean(np.maximum(0.0, ratio - 1.0)) * 100.0)
    return out


def control_metrics(t: np.ndarray, e: np.ndarray, converge_px: float) -> dict[str, float | None]:
    """Step-response metrics of the feature error e(t) = p(t) − p* (T samples, 2K coordinates).

    With y(t) = 1 − ‖e(t)‖/‖e(0)‖ (crossings linearly interpolated between samples):

    * ``rise_s`` = t(y ≥ 0.9) − t(y ≥ 0.1);
    * ``settling_s`` = earliest t (relative to t[0]) after which ‖e‖ stays ≤ max(0.05‖e(0)‖, converge_px);
      None when the last sample is still outside that band;
    * ``overshoot_pct`` = mean over coordinates j with |Δj| > 10 px of
      max(0, maxₜ (sⱼ(t) − sⱼ(0))/Δⱼ − 1)·100, where Δ = −e(0) and sⱼ(t) − sⱼ(0) = eⱼ(t) − eⱼ(0);
    * ``ee_rise_s``, ``ee_settling_s``, ``ee_overshoot_pct``: the same on the last keypoint only
      (last two columns of e).

    A value is None when undefined (never rose, never settled, no coordinate with a 10 px step).
    """
    t = np.asarray(t, np.float64)
    e = np.asarray(e, np.float64)
    if e.ndim != 2 or t.shape != (e.shape[0],) or e.shape[1] < 2 or e.shape[1] % 2:
        raise MetricsInputError(f"t {t.shape} must be (T,) and e {e.shape} (T, 2K) with K >= 1")
    if e.shape[0] == 0 or not (np.isfinite(t).all() and np.isfinite(e).all()):
        none: dict[str, float | None] = {"rise_s": None, "settling_s": None, "overshoot_pct": None}
        return {**none, **{f"ee_{k}": None for k in none}}
    full = _step_metrics(t, e, converge_px)
    ee = _step_metrics(t, e[:, -2:], converge_px)
    return {**{k: _f(v) for k, v in full.items()}, **{f"ee_{k}": _f(v) for k, v in ee.items()}}


# --------------------------------------------------------------------------------------------- Jacobian

def jacobian_metrics(jhat: np.ndarray, dq: np.ndarray, s: np.ndarray, j_true: np.ndarray | None = None,
                     horizon: int = 10, *, min_motion_px: float = 0.5) -> dict[str, float | None]:
    """Quality of the Jacobian estimate Ĵ over T servo steps.

    * ``cond_median`` = median_k κ(Ĵ_k), κ = σ_max/σ_min (steps with a zero or non-finite Ĵ skipped);
    * direction agreement over an h-step window (h = ``horizon``), for each k = 0..T−1−h:
      predicted motion a = Ĵ_k · Σ_{i=k}^{k+h−1} Δq_i, observed motion b = s_{k+h} − s_k,
      cos_k = a·b / (‖a‖‖b‖); windows where ‖a‖ or ‖b‖ < ``min_motion_px`` are skipped (noise only).
      ``dir_agree_pct`` = 100·share of cos_k > 0; ``cos_median`` = median cos_k;
    * ``rel_err_median`` = median_k ‖Ĵ_k − J_k‖_F / ‖J_k‖_F against the true Jacobian (None without
      ``j_true``; steps whose J_k is NaN or zero are skipped).

    Shapes: ``jhat`` (T, 2K, N); ``dq`` (T, N) joint displacement commanded at each step (rad);
    ``s`` (T, 2K) features (any constant offset cancels); ``j_true`` (T, 2K, N) or None.
    """
    jhat = np.asarray(jhat, np.float64)
    dq = np.asarray(dq, np.float64)
    s = np.asarray(s, np.float64)
    if jhat.ndim != 3 or dq.shape != (jhat.shape[0], jhat.shape[2]) or s.shape != jhat.shape[:2]:
        raise MetricsInputError(f"jhat {jhat.shape} must be (T, 2K, N), dq {dq.shape} (T, N), s {s.shape} (T, 2K)")
    if horizon < 1:
        raise MetricsInputError(f"horizon={horizon} must be >= 1 step")
    T = jhat.shape[0]
    out: dict[str, float | None] = {"cond_median": None, "dir_agree_pct": None, "cos_median": None,
                                    "rel_err_median": None}
    if T == 0:
        return out
    good = np.isfinite(jhat).all(axis=(1, 2)) & (np.abs(jhat).sum(axis=(1, 2)) > 0)
    if good.any():
        sv = np.linalg.svd(jhat[good], compute_uv=False)
        with np.errstate(divide="ignore"):
            kappa = np.where(sv[:, -1] > 0, sv[:, 0] / sv[:, -1], np.inf)
        out["cond_median"] = _f(np.median(kappa))
    if T > horizon:
        csum = np.concatenate([np.zeros((1, dq.shape[1])), np.cumsum(dq, axis=0)])
        cos = []
        for k in range(T - horizon):
            if not good[k]:
                continue
            a = jhat[k] @ (csum[k + horizon] - csum[k])
            b = s[k + horizon] - s[k]
            na, nb = np.linalg.norm(a), np.linalg.norm(b)
            if na >= min_motion_px and nb >= min_motion_px and np.isfinite(na * nb):
                cos.append(float(a @ b / (na * nb)))
        if cos:
            c = np.asarray(cos)
            out["dir_agree_pct"] = float(100.0 * (c > 0).mean())
            out["cos_median"] = float(np.median(c))
    if j_true is not None:
        j_true = np.asarray(j_true, np.float64)
        if j_true.shape != jhat.shape:
            raise MetricsInputError(f"j_true {j_true.shape} must match jhat {jhat.shape}")
        jn = np.linalg.norm(j_true, axis=(1, 2))
        ok = np.isfinite(j_true).all(axis=(1, 2)) & (jn > 0) & np.isfinite(jhat).all(axis=(1, 2))
        if ok.any():
            rel = np.linalg.norm(jhat[ok] - j_true[ok], axis=(1, 2)) / jn[ok]
            out["rel_err_median"] = _f(np.median(rel))
    return out


# --------------------------------------------------------------------------------------------- latency

def _p(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p95": None}
    a = np.asarray(values, np.float64)
    return {"p50": _f(np.percentile(a, 50)), "p95": _f(np.percentile(a, 95))}


def latency_ms(stamps: Sequence[Mapping[str, int]], order: Sequence[str] = STAGE_ORDER
               ) -> dict[str, dict[str, float | None]]:
    """Per-stage latency percentiles from ``stamps`` maps (stage → wall-clock ns), in ms.

    For each map, a stage's latency is its stamp minus the stamp of the previous stage in ``order``
    present in the same map (so a skipped stage, e.g. inpaint off, folds into the next one).
    Returns ``{stage: {p50, p95}}`` for every stage that had a predecessor, plus
    ``end_to_end`` = servo − capture {p50, p95} (None when no map has both). Percentiles are linear.
    """
    per: dict[str, list[float]] = {}
    e2e: list[float] = []
    first, last = order[0], order[-1]
    for st in stamps:
        prev: str | None = None
        for stage in order:
            if stage not in st:
                continue
            if prev is not None:
                per.setdefault(stage, []).append((st[stage] - st[prev]) / 1e6)
            prev = stage
        if first in st and last in st:
            e2e.append((st[last] - st[first]) / 1e6)
    out = {stage: _p(per[stage]) for stage in order if stage in per}
    out["end_to_end"] = _p(e2e)
    return out
