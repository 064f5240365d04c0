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
comparisons of equal rows, about one will look decided. The seed-by-target part of the noise is in both
the seed term and the target term, so where it dominates the interval errs wide (simulated coverage
96–99.5 % with 2–3 seeds a row); where training noise dominates, with 2 seeds, coverage is Welch's,
a little under 95 % (93–94.5 % in an independent review's simulations). A target with a non-finite
value in any seed of either row is left out of the comparison, and a comparison without any spread
(identical seeds and a constant per-target gap) decides nothing: its interval is unbounded.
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


def t_quantile(df: float) -> float:
    """t_{0.975, df}, Student's t quantile for a two-sided 95 % interval; ``df`` may be fractional
    (Welch–Satterthwaite)."""
    if df < 1:
        raise ValueError(f"degrees of freedom must be at least 1, got {df}")
    from scipy.stats import t

    return float(t.ppf(0.5 + LEVEL / 2, df))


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

    def bounds(self) -> list[float | None]:
        """``[estimate, low, high]`` for JSON, which has no infinity: ``None`` where not finite (an
        interval with nothing to measure its spread by)."""
        return [v if math.isfinite(v) else None for v in (self.estimate, self.low, self.high)]

    def text(self, digits: int = 3) -> str:
        return f"{self.estimate:+.{digits}f} [{self.low:+.{digits}f}, {self.high:+.{digits}f}]"


def paired_interval(a: np.ndarray, b: np.ndarray, *, level: float = LEVEL) -> Difference:
    """The 95 % interval of mean(a) − mean(b) over seeds and (paired) targets (see the module docstring).

    :param a: (seeds of A, targets) per-target values; column j of ``a`` and ``b`` is the same target.
    :param b: (seeds of B, targets).
    """
    if level != LEVEL:
        raise ValueError(f"only the {LEVEL:.0%} interval is implemented")
    a, b = np.atleast_2d(np.asarray(a, np.float64)), np.atleast_2d(np.asarray(b, np.float64))
    if a.shape[1] != b.shape[1] or a.size == 0 or b.size == 0:
        raise ValueError(
            f"a paired comparison needs the same targets on both sides, got {a.shape} and {b.shape}"
        )
    finite = np.isfinite(a).all(0) & np.isfinite(b).all(0)  # a target with a NaN on either side is left out
    a, b = a[:, finite], b[:, finite]
    (sa, n), sb = a.shape, b.shape[0]
    if n == 0:
        return Difference(math.nan, math.nan, math.nan, (sa, sb), 0)
    parts: list[tuple[float, float]] = []  # (variance of the estimate, its degrees of freedom)
    for x, s in ((a, sa), (b, sb)):
        if s > 1:
            parts.append((float(x.mean(1).var(ddof=1)) / s, s - 1.0))
    if n > 1:
        d = a.mean(0) - b.mean(0)
        parts.append((float(d.var(ddof=1)) / n, n - 1.0))
    var = sum(v for v, _ in parts)
    est = float(a.mean() - b.mean())
    if var <= 0:  # one value a side, or seeds and targets without any spread: nothing to decide by
        half = math.inf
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


def align_per_target(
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
