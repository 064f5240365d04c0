"""The leaderboard's statistics on synthetic data with known answers: t-intervals, the paired interval
(its coverage with few seeds, its pairing, its seed level), verdicts, and the per-target file it reads."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from predzoo.evaluation.per_target import PerTargetValues, load_per_target, save_per_target
from predzoo.leaderboard.stats import (
    CONTRADICTED,
    HOLDS,
    INCONCLUSIVE,
    Difference,
    adjusted_p_values,
    align_per_target,
    combine,
    holm,
    paired_interval,
    paper_claim,
    row_interval,
    t_interval,
    t_quantile,
    verdict,
)


def test_t_quantile_and_interval():
    assert t_quantile(2) == pytest.approx(4.3027, abs=1e-4)
    assert t_quantile(25) == pytest.approx(2.0595, abs=1e-4)  # printed tables' values
    # fractional Welch–Satterthwaite degrees of freedom, as two seeds a row give (not interpolated)
    assert t_quantile(1.5) == pytest.approx(6.0167, abs=1e-3)
    assert t_quantile(10_000) == pytest.approx(1.9602, abs=1e-3)
    mean, half, n = t_interval([1.0, 2.0, 3.0])
    assert (mean, n) == (2.0, 3) and half == pytest.approx(4.30265 * 1.0 / np.sqrt(3), rel=1e-5)
    assert np.isnan(t_interval([5.0])[1])
    # coverage: 95 % of intervals from 3 normal seeds contain the true mean
    rng = np.random.default_rng(1)
    hits = 0
    for _ in range(2000):
        m, h, _ = t_interval(rng.normal(1.0, 0.3, 3))
        hits += abs(m - 1.0) <= h
    assert 0.93 < hits / 2000 < 0.97


def synthetic(rng, seeds, delta, *, targets=300, seed_sd=0.0, target_sd=1.0, noise=0.05):
    """Rows A and B on shared targets: B = A's difficulty + delta, each seed with its own offset."""
    difficulty = rng.normal(0, target_sd, targets)
    a = np.stack([difficulty + rng.normal(0, seed_sd) + rng.normal(0, noise, targets) for _ in range(seeds)])
    b = np.stack(
        [difficulty + delta + rng.normal(0, seed_sd) + rng.normal(0, noise, targets) for _ in range(seeds)]
    )
    return a, b


def test_the_paired_interval_finds_a_known_difference_and_no_difference():
    rng = np.random.default_rng(0)
    a, b = synthetic(rng, 3, 0.1)
    d = paired_interval(b, a)
    assert d.estimate == pytest.approx(b.mean() - a.mean())
    assert d.low < 0.1 < d.high and d.low > 0 and d.side() == 1
    assert verdict(d, +1) == HOLDS and verdict(d, -1) == CONTRADICTED
    same = paired_interval(*synthetic(rng, 3, 0.0))
    assert same.low < 0 < same.high and verdict(same, +1) == INCONCLUSIVE
    # a function of the data alone, not of the targets' order: shards merge to the same interval
    flipped = paired_interval(b[:, ::-1], a[:, ::-1])
    assert flipped.low == pytest.approx(d.low, abs=1e-12) and flipped.high == pytest.approx(d.high, abs=1e-12)


def test_pairing_removes_the_spread_between_targets():
    """The targets differ by 1.0 (sd) and the rows by 0.05: only a paired comparison sees it."""
    rng = np.random.default_rng(2)
    a, b = synthetic(rng, 3, 0.05, targets=500, target_sd=1.0, noise=0.02)
    d = paired_interval(b, a)
    assert d.low > 0
    # shuffling B's targets breaks the pairing: the interval then spans the target spread
    unpaired = paired_interval(b[:, rng.permutation(500)], a)
    assert unpaired.high - unpaired.low > 5 * (d.high - d.low)


def test_seed_noise_widens_the_interval():
    """Seeds that differ more than the rows do (training noise) must keep the verdict open."""
    rng = np.random.default_rng(3)
    a, b = synthetic(rng, 3, 0.05, seed_sd=0.5, noise=0.01)
    d = paired_interval(b, a)
    assert d.low < 0.05 < d.high and d.high - d.low > 0.3
    # with the seeds averaged away, only the test term would be left and the gap would look decided
    # (what a target-only bootstrap says): with one seed a side no interval is claimed instead
    one = paired_interval(b.mean(0, keepdims=True), a.mean(0, keepdims=True))
    assert math.isinf(one.high - one.low) and verdict(one, +1) == INCONCLUSIVE


@pytest.mark.parametrize("seeds", [2, 3])
def test_coverage_is_95_percent_with_two_or_three_seeds(seeds):
    """Known truth: the rows differ by 0.2 in expectation over training noise and target draws."""
    rng = np.random.default_rng(4 + seeds)
    hits, trials = 0, 1000
    for _ in range(trials):
        a, b = synthetic(rng, seeds, 0.2, targets=200, seed_sd=0.1, target_sd=1.0, noise=0.3)
        d = paired_interval(b, a)
        hits += d.low <= 0.2 <= d.high
    assert 0.93 <= hits / trials <= 0.99, hits / trials


def test_verdicts_need_two_seeds_and_combine():
    rng = np.random.default_rng(5)
    a, b = synthetic(rng, 1, 1.0)
    d = paired_interval(b, a)
    # one seed a row: nothing measures its training noise, so no interval is claimed for it at all
    assert math.isinf(d.low) and math.isinf(d.high) and d.p_value() == 1.0
    assert d.seeds == (1, 1) and d.targets == a.shape[1] and verdict(d, +1) == INCONCLUSIVE
    three, _ = synthetic(rng, 3, 1.0)
    assert math.isinf(paired_interval(three, a).low)  # one seed on one side is enough to say nothing
    assert combine([HOLDS, HOLDS]) == HOLDS
    assert combine([HOLDS, INCONCLUSIVE]) == INCONCLUSIVE
    assert combine([HOLDS, CONTRADICTED]) == CONTRADICTED


def test_align_per_target_pairs_targets_by_token_and_falls_back_to_seed_means():
    t1 = np.array(["a", "b", "c"])
    t2 = np.array(["c", "a", "b"])  # the same targets in another order
    x = {"m": np.array([1.0, 2.0, 3.0])}
    y = {"m": np.array([30.0, 10.0, 20.0])}
    (ma, mb), clusters = align_per_target(
        [[PerTargetValues(t1, x)], [PerTargetValues(t2, y)]], [[2.0], [20.0]], "m"
    )
    assert ma.tolist() == [[1.0, 2.0, 3.0]] and mb.tolist() == [[10.0, 20.0, 30.0]] and clusters is None
    # scenes travel with their targets into the common order
    s1, s2 = np.array(["S", "S", "T"]), np.array(["T", "S", "S"])
    _, clusters = align_per_target(
        [[PerTargetValues(t1, x, s1)], [PerTargetValues(t2, y, s2)]], [[2.0], [20.0]], "m"
    )
    assert clusters.tolist() == ["S", "S", "T"]
    (ma, mb), _ = align_per_target(
        [[PerTargetValues(t1, x), None], [PerTargetValues(t2, y)]], [[2.0, 2.5], [20.0]], "m"
    )
    assert ma.tolist() == [[2.0], [2.5]] and mb.tolist() == [[20.0]]


def test_per_target_file_round_trip(tmp_path):
    path = save_per_target(tmp_path / "per_target.npz", ["x", "y"], {"minADE_10": np.array([1.5, 2.5])})
    tokens, values, scenes = load_per_target(path)
    assert tokens.tolist() == ["x", "y"] and values["minADE_10"].dtype == np.float32
    assert values["minADE_10"].tolist() == [1.5, 2.5] and scenes is None  # a file from before scenes
    path = save_per_target(path, ["x", "y"], {"minADE_10": np.array([1.5, 2.5])}, scenes=["s1", "s1"])
    loaded = load_per_target(path)
    assert loaded.scenes.tolist() == ["s1", "s1"] and list(loaded.values) == ["minADE_10"]
    with pytest.raises(ValueError, match="1 scenes for 2 targets"):
        save_per_target(path, ["x", "y"], {"minADE_10": np.array([1.5, 2.5])}, scenes=["s1"])
    assert load_per_target(tmp_path / "missing.npz") is None


def test_an_interval_with_nothing_to_measure_it_by_is_null_in_json():
    """One seed and one target a side: no spread at all, so no interval; JSON gets null, not Infinity."""
    d = paired_interval(np.array([[1.0]]), np.array([[0.5]]))
    assert d.estimate == 0.5 and math.isinf(d.high)
    assert d.bounds() == [0.5, None, None]
    assert json.loads(json.dumps(d.bounds(), allow_nan=False)) == [0.5, None, None]


def test_no_spread_decides_nothing_and_a_nan_target_is_left_out():
    """Two seeds a row with identical values and a constant per-target gap (a collapsed model) give no
    spread to measure: the interval is unbounded, the verdict inconclusive, not a zero-width "holds"."""
    a, b = np.full((2, 4), 0.5), np.full((2, 4), 0.4)
    d = paired_interval(a, b)
    assert d.estimate == pytest.approx(0.1) and math.isinf(d.low) and math.isinf(d.high)
    assert verdict(d, +1) == INCONCLUSIVE
    rng = np.random.default_rng(3)
    a, b = synthetic(rng, 3, 1.0)
    with_nan = a.copy()
    with_nan[1, 7] = np.nan  # one seed's value of target 7
    d, kept = paired_interval(with_nan, b), paired_interval(np.delete(a, 7, 1), np.delete(b, 7, 1))
    assert (d.estimate, d.low, d.high, d.targets) == (kept.estimate, kept.low, kept.high, kept.targets)
    assert d.dropped == 1 and kept.dropped == 0
    assert math.isnan(paired_interval(np.full((2, 2), np.nan), b[:, :2]).estimate)


def test_an_infinite_error_is_a_broken_model_and_decides_nothing():
    """minADE is infinite where every mode of a model was non-finite: dropping that target would compare
    the broken model only on the targets it solved, so the comparison says nothing instead."""
    rng = np.random.default_rng(4)
    a, b = synthetic(rng, 3, 1.0)
    assert verdict(paired_interval(b, a), +1) == HOLDS
    broken = b.copy()
    broken[0, 3] = np.inf
    d = paired_interval(broken, a)
    assert math.isinf(d.low) and math.isinf(d.high) and verdict(d, +1) == INCONCLUSIVE
    assert d.estimate == np.inf and d.bounds() == [None, None, None]


def scene_rows(rng, scenes, per_scene, delta, seeds=3):
    """Rows A and B where every target of a scene has the same value: its scene's draw."""
    level = rng.normal(0, 1, scenes)
    gap = rng.normal(delta, 0.3, scenes)  # the rows' difference varies by scene, not within one
    a = np.stack([np.repeat(level, per_scene) + rng.normal(0, 0.01) for _ in range(seeds)])
    b = np.stack([np.repeat(level + gap, per_scene) + rng.normal(0, 0.01) for _ in range(seeds)])
    return a, b, np.repeat(np.arange(scenes), per_scene).astype(str)


def test_scene_clustered_width_follows_the_scenes_not_the_targets():
    """All targets of a scene equal: 20 scenes of 50 targets carry the information of 20 values. The
    clustered interval equals the one over the 20 scene values, and more targets per scene leave it as it
    is, while the i.i.d. interval shrinks as if each copy were a new draw."""
    rng = np.random.default_rng(7)
    a, b, scenes = scene_rows(rng, 20, 50, 0.2)
    clustered, iid = paired_interval(b, a, scenes), paired_interval(b, a)
    per_scene = paired_interval(b[:, ::50], a[:, ::50])  # one target a scene: the 20 independent values
    assert clustered.clusters == 20 and iid.clusters == 0
    assert clustered.high - clustered.low == pytest.approx(per_scene.high - per_scene.low, rel=1e-9)
    assert clustered.estimate == pytest.approx(per_scene.estimate)
    assert (iid.high - iid.low) < 0.25 * (clustered.high - clustered.low)
    # the design effect of identical targets within a scene: (N − 1) / (G − 1), about the scene size
    assert clustered.design_effect == pytest.approx(999 / 19)
    more = paired_interval(np.repeat(b, 2, axis=1), np.repeat(a, 2, axis=1), np.repeat(scenes, 2))
    assert more.high - more.low == pytest.approx(clustered.high - clustered.low, rel=1e-9)
    # one target a scene is the i.i.d. interval exactly
    tokens = np.arange(a.shape[1]).astype(str)
    same = paired_interval(b, a, tokens)
    assert (same.low, same.high) == pytest.approx((iid.low, iid.high), rel=1e-12)
    # a cell's interval clusters the same way
    cell, cell_iid = row_interval(b, scenes), row_interval(b)
    assert cell.estimate == pytest.approx(b.mean()) and (cell.high - cell.low) > 4 * (
        cell_iid.high - cell_iid.low
    )


def test_scene_clustered_coverage_is_95_percent():
    """Known truth 0.2 with between-scene variation of the gap: clustered intervals cover about 95 %, the
    i.i.d. ones far less."""
    rng = np.random.default_rng(8)
    hits = iid_hits = 0
    trials = 400
    for _ in range(trials):
        a, b, scenes = scene_rows(rng, 30, 20, 0.2)
        b = b + rng.normal(0, 0.05, b.shape)  # a little noise within the scene too
        hits += (d := paired_interval(b, a, scenes)).low <= 0.2 <= d.high
        iid_hits += (d := paired_interval(b, a)).low <= 0.2 <= d.high
    assert 0.92 <= hits / trials <= 0.99, hits / trials
    assert iid_hits / trials < 0.6, iid_hits / trials


def known(p: float, seeds: int = 3) -> Difference:
    """A difference whose two-sided p-value is ``p`` (normal: df huge, se 1)."""
    from scipy.stats import norm

    z = float(norm.isf(p / 2))
    return Difference(z, z - 1.96, z + 1.96, (seeds, seeds), 100, se=1.0, df=1e12)


def test_holm_by_hand():
    """p = .01, .04, .03, .005 (m = 4): .005 ≤ .05/4 and .01 ≤ .05/3 are decided, .03 > .05/2 stops it,
    so .04 is not decided either; adjusted p = .03, .06, .06, .02."""
    diffs = [known(0.01), known(0.04), known(0.03), known(0.005)]
    assert [d.p_value() for d in diffs] == pytest.approx([0.01, 0.04, 0.03, 0.005], rel=1e-6)
    adjusted = holm(diffs)
    assert [d.side() for d in adjusted] == [1, 0, 0, 1]
    assert [verdict(d, +1) for d in diffs] == [HOLDS] * 4  # each alone at 95 %
    assert [verdict(d, +1) for d in adjusted] == [HOLDS, INCONCLUSIVE, INCONCLUSIVE, HOLDS]
    assert [d.level for d in adjusted] == pytest.approx(
        [1 - 0.05 / 3, 1 - 0.05 / 2, 1 - 0.05 / 2, 1 - 0.05 / 4]
    )
    assert adjusted_p_values(diffs) == pytest.approx([0.03, 0.06, 0.06, 0.02], rel=1e-6)
    # a family of one is the unadjusted interval
    (alone,) = holm([diffs[1]])
    assert (alone.low, alone.high, alone.level) == pytest.approx(
        (diffs[1].low, diffs[1].high, 0.95), abs=1e-3
    )
    # a one-seed comparison cannot be decided: it stays outside the family, unadjusted, and m counts only
    # the others (so a decidable 0.02 alone is tested at 5 %)
    mixed = holm([known(1e-9, seeds=1), known(0.02)])
    assert mixed[0] == known(1e-9, seeds=1) and verdict(mixed[0], +1) == INCONCLUSIVE
    assert mixed[1].level == pytest.approx(0.95) and verdict(mixed[1], +1) == HOLDS
    assert adjusted_p_values([known(1e-9, seeds=1), known(0.02)]) == [None, pytest.approx(0.02)]


def test_welch_satterthwaite_degrees_of_freedom_by_hand():
    """Seed means only (one column): two rows of two seeds, variances 0.5 and 2 of the seed means, give
    var = 0.5/2 + 2/2 = 1.25 and df = 1.25² / (0.25² + 1²) = 1.4706; the half-width is t(df) · √var."""
    a, b = np.array([[0.0], [1.0]]), np.array([[0.0], [2.0]])
    d = paired_interval(a, b)
    assert d.df == pytest.approx(1.25**2 / (0.25**2 + 1.0), rel=1e-12)
    assert (d.high - d.low) / 2 == pytest.approx(t_quantile(d.df) * math.sqrt(1.25), rel=1e-12)
    assert d.estimate == pytest.approx(-0.5) and d.targets == 0


def test_scenes_come_from_any_file_that_records_them_and_must_agree():
    tokens = np.array(["a", "b", "c"])
    x = {"m": np.array([1.0, 2.0, 3.0])}
    with_scenes = PerTargetValues(tokens, x, np.array(["S", "S", "T"]))
    _, clusters = align_per_target([[PerTargetValues(tokens, x)], [with_scenes]], [[2.0], [2.0]], "m")
    assert clusters.tolist() == ["S", "S", "T"]  # an older file without scenes does not drop them
    other = PerTargetValues(tokens, x, np.array(["S", "U", "T"]))
    with pytest.raises(ValueError, match="disagree on the scene of 'b'"):
        align_per_target([[with_scenes], [other]], [[2.0], [2.0]], "m")
    # a NaN target is left out with its scene: two scenes down to one decide nothing
    a = np.array([[1.0, 2.0, np.nan], [1.5, 2.5, 0.0]])
    d = paired_interval(a, a + 0.1, np.array(["S", "S", "T"]))
    assert d.clusters == 1 and math.isinf(d.high)


def test_paper_differences_at_rounding_level_are_no_claim():
    assert paper_claim(None) == 0
    assert paper_claim(1.02 - 1.03) == 0 and paper_claim(0.01) == 0 and paper_claim(-0.0) == 0
    assert paper_claim(1.31 - 1.35) == -1 and paper_claim(0.02) == 1
