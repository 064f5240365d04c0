"""Intervals over seeds and paired comparisons between leaderboard rows.

Two sources of noise sit under every number of a leaderboard: training (another seed, another model)
and the test targets (another draw of scenes). A difference between two rows is trusted only when it
survives both:

- A **cell** is the mean over seeds ± the half-width of a 95 % Student-t interval over the seeds'
  means (:func:`t_interval`); one seed has no interval.
- A **comparison** of rows A and B on one metric (:func:`paired_interval`) adds the two variances of
  the difference of the means: training noise, from the spread of each row's seed means
  (s²_A / S_A + s²_B / S_B: seed s of A and seed s of B are unrelated models), and test-target
  sampling, from the spread over targets of the paired per-target difference of the seed-averaged
  rows (var(d_t) / N: both rows are scored on the same targets, so the target-to-target spread, far
  larger than any gap between models, cancels). The 95 % interval is Student-t with the
  Welch–Satterthwaite degrees of freedom of that sum — with 2 or 3 seeds a handful, so the interval
  is as wide as so few seeds warrant. (A percentile bootstrap over seeds, tried first, covered far
  less than 95 % with 2–3 seeds: resampling three values cannot see how far a fourth might fall.)
  Where a run has no per-target values (``per_target.npz``, finished by an older predzoo), its seed
  mean stands in and the target term is left out.
- A **verdict** on a claim "A < B" (or ">"): *holds* when the interval lies on the claim's side of zero,
  *contradicted* when it lies on the other side, *inconclusive* when it contains zero, and also when a
  row has a single seed: then the interval covers the targets only, not training noise, and says
  nothing about the method (see :data:`MIN_SEEDS`).

Each interval is a 95 % interval on its own (no correction for the number of comparisons): of twenty
comparisons of equal rows, about one will look decided.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

HOLDS, CONTRADICTED, INCONCLUSIVE = "holds", "contradicted", "inconclusive"
LEVEL = 0.95
#: seeds a row needs on each side before a comparison may decide anything
MIN_SEEDS = 2

#: two-sided 97.5 % quantiles of Student's t by degrees of freedom
_T975 = {
    1: 12.7062,
    2: 4.3027,
    3: 3.1824,
    4: 2.7764,
    5: 2.5706,
    6: 2.4469,
    7: 2.3646,
    8: 2.3060,
    9: 2.2622,
    10: 2.2281,
    12: 2.1788,
    15: 2.1314,
    20: 2.0860,
    30: 2.0423,
    60: 2.0003,
    120: 1.9799,
}


def t_quantile(df: float) -> float:
    """t_{0.975, df}: exact from the table, linear in 1/df between its entries (and for fractional
    Welch–Satterthwaite df), 1.96 beyond 120."""
    if df < 1:
        raise ValueError(f"degrees of freedom must be at least 1, got {df}")
    if df in _T975:
        return _T975[df]
    keys = sorted(_T975)
    if df > keys[-1]:
        lo, hi, qlo, qhi = keys[-1], math.inf, _T975[keys[-1]], 1.959964
    else:
        hi = next(k for k in keys if k > df)
        lo = max(k for k in keys if k < df)
        qlo, qhi = _T975[lo], _T975[hi]
    w = (1 / lo - 1 / df) / (1 / lo - (0 if hi == math.inf else 1 / hi))
    return qlo + w * (qhi - qlo)


def t_interval(values: Sequence[float]) -> tuple[float, float, int]:
    """(mean, half-width of the 95 % t-interval, n) of the seeds' values; half-width NaN for one seed."""
    x = np.asarray(values, np.float64)
    n = int(x.size)
    if n == 0:
        return math.nan, math.nan, 0
    if n == 1:
        return float(x[0]), math.nan, 1
    return float(x.mean()), t_quantile(n - 1) * float(x.std(ddof=1)) / math.sqrt(n), n


@dataclass(frozen=True)
class Difference:
    """mean(A) − mean(B) on one metric with its 95 % interval."""

    estimate: float
    low: float
    high: float
    #: seeds of A and of B
    seeds: tuple[int, int]
    #: test targets the pairing used (0: seed means only, no per-target values)
    targets: int

    def side(self) -> int:
        """+1 when the interval lies above zero, −1 below, 0 when it contains zero."""
        return 1 if self.low > 0 else (-1 if self.high < 0 else 0)

    def text(self, digits: int = 3) -> str:
        return f"{self.estimate:+.{digits}f} [{self.low:+.{digits}f}, {self.high:+.{digits}f}]"


def paired_interval(a: np.ndarray, b: np.ndarray, *, level: float = LEVEL) -> Difference:
    """The 95 % interval of mean(a) − mean(b) over seeds and (paired) targets (see the module docstring).

    :param a: (seeds of A, targets) per-target values; column j of ``a`` and ``b`` is the same target.
    :param b: (seeds of B, targets).
    """
    if level != LEVEL:
        raise ValueError(f"only the {LEVEL:.0%} interval is tabulated")
    a, b = np.atleast_2d(np.asarray(a, np.float64)), np.atleast_2d(np.asarray(b, np.float64))
    if a.shape[1] != b.shape[1] or a.size == 0 or b.size == 0:
        raise ValueError(
            f"a paired comparison needs the same targets on both sides, got {a.shape} and {b.shape}"
        )
    (sa, n), sb = a.shape, b.shape[0]
    parts: list[tuple[float, float]] = []  # (variance of the estimate, its degrees of freedom)
    for x, s in ((a, sa), (b, sb)):
        if s > 1:
            parts.append((float(x.mean(1).var(ddof=1)) / s, s - 1.0))
    if n > 1:
        d = a.mean(0) - b.mean(0)
        parts.append((float(d.var(ddof=1)) / n, n - 1.0))
    var = sum(v for v, _ in parts)
    est = float(a.mean() - b.mean())
    if var <= 0:  # identical rows, or one value a side: no spread to measure
        half = 0.0 if parts else math.inf
    else:
        df = var**2 / sum(v**2 / k for v, k in parts if v > 0)
        half = t_quantile(max(1.0, df)) * math.sqrt(var)
    return Difference(est, est - half, est + half, (sa, sb), n if n > 1 else 0)


def verdict(diff: Difference, expected: int) -> str:
    """*holds* / *contradicted* / *inconclusive* for the claim sign(A − B) == ``expected`` (±1)."""
    if min(diff.seeds) < MIN_SEEDS:
        return INCONCLUSIVE
    side = diff.side()
    return INCONCLUSIVE if side == 0 else (HOLDS if side == expected else CONTRADICTED)


def combine(verdicts: Sequence[str]) -> str:
    """A claim made of several comparisons: holds if all hold, contradicted if any is."""
    if verdicts and all(v == HOLDS for v in verdicts):
        return HOLDS
    return CONTRADICTED if CONTRADICTED in verdicts else INCONCLUSIVE


#: one finished seed's per-target values: (tokens, metric → values), or ``None`` when not stored
PerTarget = tuple[np.ndarray, Mapping[str, np.ndarray]] | None


def aligned(
    groups: Sequence[Sequence[PerTarget]], means: Sequence[Sequence[float]], metric: str
) -> list[np.ndarray]:
    """Each group's (seeds, targets) matrix of ``metric`` over the targets every seed of every group has.

    Falls back to (seeds, 1) matrices of the seed means when any seed lacks per-target values (or the
    groups share no target), so a comparison still resamples the seeds.
    """
    per = [list(g) for g in groups]
    usable = all(p is not None and metric in p[1] for g in per for p in g) and all(per)
    if usable:
        common: set[str] | None = None
        for g in per:
            for p in g:
                assert p is not None
                toks = set(p[0].tolist())
                common = toks if common is None else common & toks
        order = sorted(common or ())
        if order:
            out = []
            for g in per:
                rows = []
                for p in g:
                    assert p is not None
                    where = {t: i for i, t in enumerate(p[0].tolist())}
                    rows.append(np.asarray(p[1][metric], np.float64)[[where[t] for t in order]])
                out.append(np.stack(rows))
            return out
    return [np.asarray(m, np.float64).reshape(-1, 1) for m in means]
