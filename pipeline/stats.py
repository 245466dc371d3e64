"""Confidence intervals for success rates, and the view-invariance statistics of embeddings.

* `wilson(k, n)`: Wilson score interval of a binomial proportion (Wilson 1927), the usual choice for
  small n and rates near 0 or 1 (a Wald interval collapses to a point there).
* `paired_difference(a, b)`: difference of two success rates measured on the same episodes (same
  task, view and initial scene), with Newcombe's hybrid score interval for paired proportions
  (Newcombe 1998, method 10), built from the two Wilson intervals and the correlation of the pairs.
* `unpaired_difference(k1, n1, k2, n2)`: the same for two independent samples of episodes (different
  initial scenes), Newcombe's hybrid score interval for independent proportions (1998, method 10).
* `mean_ci(x)`: mean with a normal-approximation 95% interval (t quantile for small n).
* `invariance(ref, moved)`: how far embeddings of the same frames move when the camera moves:
  cosine similarity, unit-normalised L2 and the invariance ratio (module docstring of that function).
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

Z95 = 1.959963984540054


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """(low, high) of the Wilson score interval for k successes in n trials."""
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= k <= n:
        raise ValueError(f"successes {k} must lie in 0..{n}")
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def paired_difference(a: Sequence[bool], b: Sequence[bool], z: float = Z95) -> tuple[float, float, float]:
    """(rate(a) - rate(b), low, high) for outcomes of two policies on the same n episodes, in order."""
    if len(a) != len(b) or not a:
        raise ValueError(f"paired outcomes need two equal, non-empty lists; got {len(a)} and {len(b)}")
    n = len(a)
    both = sum(1 for x, y in zip(a, b) if x and y)
    only_a = sum(1 for x, y in zip(a, b) if x and not y)
    only_b = sum(1 for x, y in zip(a, b) if y and not x)
    neither = n - both - only_a - only_b
    p1, p2 = (both + only_a) / n, (both + only_b) / n
    l1, u1 = wilson(both + only_a, n, z)
    l2, u2 = wilson(both + only_b, n, z)
    margins = (both + only_a) * (only_b + neither) * (both + only_b) * (only_a + neither)
    phi = (both * neither - only_a * only_b) / math.sqrt(margins) if margins else 0.0
    d = p1 - p2
    low = d - math.sqrt(max(0.0, (p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2))
    high = d + math.sqrt(max(0.0, (u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2))
    return d, max(-1.0, low), min(1.0, high)


def unpaired_difference(k1: int, n1: int, k2: int, n2: int, z: float = Z95) -> tuple[float, float, float]:
    """(k1/n1 - k2/n2, low, high) for success counts on two independent sets of episodes."""
    if n1 <= 0 or n2 <= 0:
        raise ValueError(f"unpaired outcomes need two non-empty samples; got {n1} and {n2} episodes")
    p1, p2 = k1 / n1, k2 / n2
    (l1, u1), (l2, u2) = wilson(k1, n1, z), wilson(k2, n2, z)
    d = p1 - p2
    return d, max(-1.0, d - math.hypot(p1 - l1, u2 - p2)), min(1.0, d + math.hypot(u1 - p1, p2 - l2))


# Two-sided 97.5% quantiles of Student's t for n - 1 = 1..30 degrees of freedom; Z95 beyond.
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
         2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
         2.045, 2.042)


def mean_ci(x: Sequence[float]) -> tuple[float, float, float]:
    """(mean, low, high): the mean of x with a 95% interval, mean +- t * sd / sqrt(n)."""
    a = np.asarray(x, dtype=np.float64)
    if a.size == 0:
        raise ValueError("mean_ci needs at least one value")
    m = float(a.mean())
    if a.size == 1:
        return m, m, m
    q = _T975[a.size - 2] if a.size - 1 <= len(_T975) else Z95
    half = q * float(a.std(ddof=1)) / math.sqrt(a.size)
    return m, m - half, m + half


def unit(x: np.ndarray) -> np.ndarray:
    """Rows scaled to unit L2 norm (zero rows stay zero)."""
    x = np.asarray(x, dtype=np.float64)
    n = np.linalg.norm(x, axis=1, keepdims=True)
    return np.divide(x, n, out=np.zeros_like(x), where=n > 0)


COLLAPSE_EPS = 1e-6   # mean distance between different frames below this: the encoder maps them to one point


def invariance(ref: np.ndarray, moved: np.ndarray, seed: int = 0, resamples: int = 1000) -> dict:
    """Statistics of N frames embedded twice, `ref` from the training view and `moved` from another
    view, both [N, D] with row i the same scene state:

    * cosine: mean over frames of cos(ref_i, moved_i), with a 95% interval (mean_ci);
    * l2: mean of |ref_i/|ref_i| - moved_i/|moved_i||, in [0, 2], with its interval;
    * ratio: the across-view distance of the same frame divided by the distance between different
      frames of the training view (mean over pairs i != j of |u(ref_i) - u(ref_j)|). 0: the view does
      not move the embedding at all; 1: moving the camera moves it as far as changing the scene. Its
      95% interval comes from a bootstrap over frames. An encoder that maps every frame to one point
      has cosine 1 and l2 0 but no ratio: `collapsed` is true and `ratio` None, never "invariant".
    """
    ref, moved = np.asarray(ref, dtype=np.float64), np.asarray(moved, dtype=np.float64)
    if ref.shape != moved.shape or ref.ndim != 2 or len(ref) < 2:
        raise ValueError(f"invariance needs two [N >= 2, D] arrays of the same shape, got {ref.shape} and {moved.shape}")
    u, v = unit(ref), unit(moved)
    cos = (u * v).sum(1)
    l2 = np.linalg.norm(u - v, axis=1)
    between = np.linalg.norm(u[:, None] - u[None], axis=-1)      # [N, N], 0 on the diagonal
    n = len(u)
    off = ~np.eye(n, dtype=bool)
    den = float(between[off].mean())
    out = {"n": n, "cosine": float(cos.mean()), "cosine_ci": list(mean_ci(cos)[1:]),
           "l2": float(l2.mean()), "l2_ci": list(mean_ci(l2)[1:]), "between": den,
           "collapsed": bool(den < COLLAPSE_EPS), "ratio": None, "ratio_ci": None}
    if out["collapsed"]:
        return out
    out["ratio"] = float(l2.mean() / den)
    rng = np.random.default_rng(seed)
    ratios = []
    for _ in range(resamples):
        idx = rng.integers(n, size=n)
        sub = between[np.ix_(idx, idx)]
        mask = idx[:, None] != idx[None, :]          # pairs of different frames in the resample
        if mask.any() and sub[mask].mean() >= COLLAPSE_EPS:
            ratios.append(l2[idx].mean() / sub[mask].mean())
    if ratios:
        lo, hi = np.percentile(ratios, [2.5, 97.5])
        out["ratio_ci"] = [float(lo), float(hi)]
    return out
