"""The paper's qualitative findings, checked against the numbers a leaderboard measured.

Each finding is *holds*, *does not hold* or *not measured* (a run it needs is missing or failed). The
comparison is on the mean over seeds, strict (a tie does not hold); the detail gives the numbers, with
the std over seeds when there are several, so a reader can judge whether a gap is within the noise.

Decoders are recognised by their plugin (``pgp``, ``traversal_only``, ``lv_only``, ...) with the
:data:`~predzoo.leaderboard.plan.COMPARISON_ENCODER`; the encoder ablation by the preset names of
``registry.toml`` (``suc``, ``suc_prox``, ``suc_prox_attn``) with the ``pgp`` decoder.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from predzoo.leaderboard.plan import COMPARISON_ENCODER

HOLDS, DOES_NOT_HOLD, NOT_MEASURED = "holds", "does not hold", "not measured"
#: decoders that decode along sampled lane-graph traversals, and the paper's other decoders (Table 3).
TRAVERSAL_DECODERS = ("pgp", "traversal_only")
OTHER_DECODERS = ("mtp", "lv_only", "goals_lv")
#: the encoder presets of Table 2's first three rows, in order.
ENCODER_STEPS = ("suc", "suc_prox", "suc_prox_attn")

Combo = tuple[str, str]
Results = Mapping[Combo, Sequence[Mapping[str, float]]]


@dataclass(frozen=True)
class Finding:
    id: str
    claim: str
    status: str
    detail: str
    #: the means it rests on, by combination label
    values: dict[str, float] = field(default_factory=dict)


class _Numbers:
    """Means and stds of the measured combinations."""

    def __init__(self, results: Results, plugins: Mapping[str, str]) -> None:
        self.results = {c: list(r) for c, r in results.items() if r}
        self.plugins = plugins

    def stats(self, combo: Combo, metric: str) -> tuple[float, float, int] | None:
        vals = np.array([r[metric] for r in self.results.get(combo, ()) if metric in r], np.float64)
        if vals.size == 0 or not np.isfinite(vals).all():
            return None
        return float(vals.mean()), float(vals.std(ddof=1)) if vals.size > 1 else 0.0, int(vals.size)

    def mean(self, combo: Combo, metric: str) -> float | None:
        s = self.stats(combo, metric)
        return None if s is None else s[0]

    def text(self, combo: Combo, metric: str) -> str:
        s = self.stats(combo, metric)
        if s is None:
            return "–"
        mean, std, n = s
        label = f"{combo[0]}+{combo[1]}"
        return f"{label} {mean:.4f}" + (f" ± {std:.4f}" if n > 1 else "")

    def decoder(self, plugin: str, metric: str, encoder: str = COMPARISON_ENCODER) -> Combo | None:
        """The measured ``encoder`` combination whose decoder is ``plugin`` (the preset of that name first)."""
        candidates = [c for c in self.results if c[0] == encoder and self.plugins.get(c[1], c[1]) == plugin]
        candidates.sort(key=lambda c: c[1] != plugin)
        return next((c for c in candidates if self.mean(c, metric) is not None), None)


def _pair(n: _Numbers, fid: str, claim: str, metric: str, better: str, worse: str, need: str) -> Finding:
    """``better``'s mean of ``metric`` is above ``worse``'s (both decoder plugins, with gat2)."""
    a, b = n.decoder(better, metric), n.decoder(worse, metric)
    if a is None or b is None:
        missing = ", ".join(p for p, c in ((better, a), (worse, b)) if c is None)
        return Finding(fid, claim, NOT_MEASURED, f"needs {need}; no {metric} for: {missing}")
    va, vb = n.mean(a, metric), n.mean(b, metric)
    assert va is not None and vb is not None
    status = HOLDS if va > vb else DOES_NOT_HOLD
    sign = ">" if va > vb else ("=" if va == vb else "<")
    detail = f"{metric}: {n.text(a, metric)} {sign} {n.text(b, metric)}"
    return Finding(fid, claim, status, detail, {f"{a[0]}+{a[1]}": va, f"{b[0]}+{b[1]}": vb})


def findings(results: Results, decoder_plugins: Mapping[str, str] | None = None) -> list[Finding]:
    """Check the paper's four qualitative findings.

    :param results: (encoder preset, decoder preset) → the metrics of each finished seed.
    :param decoder_plugins: decoder preset → its plugin name (default: the preset name).
    """
    n = _Numbers(results, decoder_plugins or {})
    out = []

    # 1. Table 3: traversal-conditioned decoders go off-road least.
    claim = "Traversal-conditioned decoders (Traversals + LV, Traversal only) have the lowest off-road rate (Table 3)"
    metric = "OffRoadRate"
    trav = [c for p in TRAVERSAL_DECODERS if (c := n.decoder(p, metric))]
    other = [c for p in OTHER_DECODERS if (c := n.decoder(p, metric))]
    if not trav or not other:
        out.append(
            Finding(
                "offroad",
                claim,
                NOT_MEASURED,
                f"needs {COMPARISON_ENCODER} with a traversal-conditioned decoder ({', '.join(TRAVERSAL_DECODERS)}) "
                f"and another ({', '.join(OTHER_DECODERS)}); measured: "
                + (", ".join(f"{c[1]}" for c in trav + other) or "none"),
            )
        )
    else:
        worst = max(trav, key=lambda c: n.mean(c, metric) or 0.0)
        best_other = min(other, key=lambda c: n.mean(c, metric) or 0.0)
        vw, vo = n.mean(worst, metric), n.mean(best_other, metric)
        assert vw is not None and vo is not None
        status = HOLDS if vw < vo else DOES_NOT_HOLD
        detail = (
            f"{metric}: highest traversal-conditioned {n.text(worst, metric)} "
            f"{'<' if vw < vo else ('=' if vw == vo else '>')} lowest other {n.text(best_other, metric)}"
        )
        values = {f"{c[0]}+{c[1]}": n.mean(c, metric) or 0.0 for c in trav + other}
        out.append(Finding("offroad", claim, status, detail, values))

    # 2. Table 4: sampled traversals spread the modes over more lanes than the latent variable alone.
    out.append(
        _pair(
            n,
            "lanes",
            "Traversals + LV reaches more distinct final lanes than LV only (Table 4)",
            "lanes_10",
            "pgp",
            "lv_only",
            f"{COMPARISON_ENCODER} with pgp and lv_only",
        )
    )
    # 3. Table 5: the latent variable adds longitudinal (speed) diversity to the traversals.
    out.append(
        _pair(
            n,
            "speed",
            "Traversals + LV has a higher σ²speed than Traversal only (Table 5)",
            "var_speed_10",
            "pgp",
            "traversal_only",
            f"{COMPARISON_ENCODER} with pgp and traversal_only",
        )
    )

    # 4. Table 2: proximal edges, then agent-node attention, each lower minADE_10.
    claim = (
        "Proximal edges and agent-node attention improve minADE_10 (suc → suc_prox → suc_prox_attn, Table 2)"
    )
    metric = "minADE_10"
    steps = [n.decoder("pgp", metric, encoder=e) for e in ENCODER_STEPS]
    if any(c is None for c in steps):
        missing = ", ".join(e for e, c in zip(ENCODER_STEPS, steps, strict=True) if c is None)
        out.append(
            Finding(
                "encoder",
                claim,
                NOT_MEASURED,
                f"needs pgp with {', '.join(ENCODER_STEPS)}; missing: {missing}",
            )
        )
    else:
        combos = [c for c in steps if c is not None]
        vals = [n.mean(c, metric) or 0.0 for c in combos]
        prox, attn = vals[1] < vals[0], vals[2] < vals[1]
        status = HOLDS if prox and attn else DOES_NOT_HOLD
        detail = (
            f"{metric}: {n.text(combos[0], metric)} → {n.text(combos[1], metric)} "
            f"({'better' if prox else 'not better'}) → {n.text(combos[2], metric)} ({'better' if attn else 'not better'})"
        )
        out.append(
            Finding(
                "encoder",
                claim,
                status,
                detail,
                {f"{c[0]}+{c[1]}": v for c, v in zip(combos, vals, strict=True)},
            )
        )
    return out
