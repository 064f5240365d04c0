"""Plots drawn from the vector scene data alone (no raster map): one sample with its predictions, and
bar charts of metrics across models.

Figures are built with matplotlib's object API on the Agg canvas (no pyplot state, no GUI backend), so
plotting is safe in worker processes and takes a fraction of a second per sample. Samples are drawn in
the agent frame: the target at the origin heading up (+y), its left to the left (−x).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, ParamSpec, TypeVar

import matplotlib
import matplotlib.style
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.collections import LineCollection
from matplotlib.colors import ListedColormap, Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import MaxNLocator

from predzoo.evaluation.metrics import Results, as_numpy, summarize
from predzoo.schema import SceneSample

if TYPE_CHECKING:
    from predzoo.data.batch import Batch
    from predzoo.model.types import Prediction

P = ParamSpec("P")
R = TypeVar("R")

#: the default map extent (x_min, x_max, y_min, y_max), metres in the agent frame.
EXTENT = (-50.0, 50.0, -20.0, 80.0)

LANE_COLOR = "#8c8c8c"
SUCC_COLOR = "#5a5a5a"
PROX_COLOR = "#9467bd"
TRAVERSAL_COLOR = "#ff7f0e"
VEHICLE_COLOR = "#1f77b4"
PEDESTRIAN_COLOR = "#2ca02c"
TARGET_COLOR = "#d62728"
GT_COLOR = "black"
MODE_CMAP = "plasma_r"
#: the least likely mode is drawn with the colour at this fraction of the map (pale yellow is unreadable).
MODE_CMAP_FLOOR = 0.25


@dataclass
class _Scene:
    """What a plot needs of one sample, from a SceneSample or a batch row alike."""

    nodes: list[np.ndarray]  # per node (L_i, 2) poses
    succ: np.ndarray  # (Es, 2)
    prox: np.ndarray  # (Ep, 2)
    agents: np.ndarray  # (A, T, 6)
    agent_mask: np.ndarray  # (A, T)
    target: np.ndarray  # (T, 5)
    target_mask: np.ndarray  # (T,)
    future: np.ndarray  # (F, 2)
    token: str


def _scene_of_sample(s: SceneSample) -> _Scene:
    offsets = s.node_offsets()
    return _Scene(
        nodes=np.split(s.node_poses[:, :2].astype(np.float64), offsets[1:-1]) if s.num_nodes else [],
        succ=s.succ_edges,
        prox=s.prox_edges,
        agents=s.agent_hist,
        agent_mask=s.agent_hist_mask,
        target=s.target_hist,
        target_mask=s.target_hist_mask,
        future=s.target_future,
        token=s.token,
    )


def _scene_of_batch(batch: Batch, i: int) -> _Scene:
    n_max = batch.max_nodes
    feats = batch.node_feats[i].cpu().numpy()
    pose_mask = batch.node_pose_mask[i].cpu().numpy()
    real = np.flatnonzero(batch.node_mask[i].cpu().numpy())
    nodes = [feats[n, pose_mask[n], :2].astype(np.float64) for n in real]
    src, dst = batch.edge_index.cpu().numpy()
    etype = batch.edge_type.cpu().numpy()
    mine = src // n_max == i
    edges = np.stack([src[mine] - i * n_max, dst[mine] - i * n_max], axis=1)
    return _Scene(
        nodes=nodes,
        succ=edges[etype[mine] == 0],
        prox=edges[etype[mine] == 1],
        agents=batch.agent_hist[i].cpu().numpy(),
        agent_mask=batch.agent_hist_mask[i].cpu().numpy(),
        target=batch.target_hist[i].cpu().numpy(),
        target_mask=batch.target_hist_mask[i].cpu().numpy(),
        future=batch.target_future[i].cpu().numpy(),
        token=batch.tokens[i],
    )


def _draw_graph(ax, scene: _Scene) -> None:
    nodes = scene.nodes
    ax.add_collection(LineCollection(nodes, colors=LANE_COLOR, linewidths=1.4, zorder=2))
    if scene.succ.size:
        tail = np.array([nodes[u][-1] for u in scene.succ[:, 0]])
        head = np.array([nodes[v][0] for v in scene.succ[:, 1]])
        d = head - tail
        ax.quiver(
            *tail.T,
            *d.T,
            angles="xy",
            scale_units="xy",
            scale=1,
            color=SUCC_COLOR,
            alpha=0.8,
            width=0.0025,
            headwidth=4,
            headlength=4,
            headaxislength=3.5,
            zorder=3,
        )
    if scene.prox.size:
        pairs = scene.prox[scene.prox[:, 0] < scene.prox[:, 1]]
        mid = np.array([n.mean(axis=0) for n in nodes])
        segs = np.stack([mid[pairs[:, 0]], mid[pairs[:, 1]]], axis=1)
        ax.add_collection(
            LineCollection(
                segs, colors=PROX_COLOR, linewidths=0.9, linestyles=(0, (2, 2)), alpha=0.7, zorder=2
            )
        )


def _draw_traversals(ax, scene: _Scene, traversals: np.ndarray) -> None:
    """Visited nodes, wider and more opaque the more sampled traversals pass through them."""
    visits = traversals[(traversals >= 0) & (traversals < len(scene.nodes))].astype(np.int64)
    if visits.size == 0:
        return
    freq = np.bincount(visits, minlength=len(scene.nodes)) / traversals.shape[0]
    hit = np.flatnonzero(freq > 0)
    share = freq[hit] / freq[hit].max()
    colors = np.zeros((hit.size, 4))
    colors[:] = (1.0, 0.5, 0.05, 0.0)
    colors[:, 3] = 0.12 + 0.33 * share
    ax.add_collection(
        LineCollection([scene.nodes[n] for n in hit], colors=colors, linewidths=3 + 7 * share, zorder=1)
    )


def _draw_agents(ax, scene: _Scene) -> None:
    for ped, color, marker in ((False, VEHICLE_COLOR, "s"), (True, PEDESTRIAN_COLOR, "o")):
        # an agent's flag is constant; read it (and its current position) at its last valid step
        last = scene.agent_mask.shape[1] - 1 - np.argmax(scene.agent_mask[:, ::-1], axis=1)
        flag = scene.agents[np.arange(len(last)), last, 5] > 0.5 if len(last) else np.zeros(0, bool)
        rows = np.flatnonzero(scene.agent_mask.any(axis=1) & (flag == ped))
        if rows.size == 0:
            continue
        hist = [scene.agents[a, scene.agent_mask[a], :2] for a in rows]
        ax.add_collection(LineCollection(hist, colors=color, linewidths=1.2, alpha=0.8, zorder=4))
        now = scene.agents[rows, last[rows], :2]
        ax.scatter(*now.T, s=22, marker=marker, color=color, edgecolors="white", linewidths=0.5, zorder=5)


def _draw_modes(ax, fig: Figure, traj: np.ndarray, probs: np.ndarray) -> None:
    """Modes coloured and weighted by probability, the least likely drawn first."""
    order = np.argsort(probs)
    pmax = float(probs.max()) if probs.size else 1.0
    norm = Normalize(vmin=0.0, vmax=max(pmax, 1e-9))
    full = matplotlib.colormaps[MODE_CMAP]
    cmap = ListedColormap(full(np.linspace(MODE_CMAP_FLOOR, 1.0, 256)))
    share = probs[order] / max(pmax, 1e-9)
    colors = cmap(norm(probs[order]))
    colors[:, 3] = 0.45 + 0.55 * share
    paths = np.concatenate([np.zeros((traj.shape[0], 1, 2)), traj], axis=1)[order]
    ax.add_collection(LineCollection(list(paths), colors=colors, linewidths=1.0 + 1.8 * share, zorder=7))
    ax.scatter(*paths[:, -1].T, s=14, color=colors, zorder=8)
    mappable = ScalarMappable(norm=norm, cmap=cmap)
    bar = fig.colorbar(mappable, cax=fig.add_axes((0.87, 0.3, 0.022, 0.5)))
    bar.set_label("mode probability", fontsize=8)
    bar.ax.tick_params(labelsize=7)


def _default_style(fn: Callable[P, R]) -> Callable[P, R]:
    """Draw under matplotlib's default style: the devkit's map API switches the global style to
    seaborn-whitegrid when imported, and a plot must not depend on what was imported before it."""

    @functools.wraps(fn)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        with matplotlib.style.context("default"):
            return fn(*args, **kwargs)

    return wrapper


@_default_style
def plot_first_samples(batch: Batch, prediction: Prediction, folder: Path, decoder: str, count: int) -> None:
    """``folder/sample-J.png`` for the first ``count`` targets of a batch and their predictions."""
    folder.mkdir(exist_ok=True)
    for j in range(min(count, batch.size)):
        plot_sample(
            (batch, j), prediction, folder / f"sample-{j}.png", title=f"{batch.tokens[j][:8]}… {decoder}"
        )


def plot_sample(
    sample_or_batch_item: SceneSample | tuple[Batch, int],
    prediction: Prediction | None = None,
    path: str | Path | None = None,
    title: str | None = None,
    *,
    index: int | None = None,
    extent: Sequence[float] = EXTENT,
    size: float = 7.0,
    dpi: int = 110,
) -> Figure | Path:
    """Draw one sample (agent frame) and, if given, its predicted modes and sampled traversals.

    :param sample_or_batch_item: a :class:`SceneSample`, or ``(batch, i)`` for row ``i`` of a batch.
    :param prediction: a batched :class:`~predzoo.model.types.Prediction`; the row drawn is ``i`` for
        a batch item, else ``index`` (default 0).
    :param path: write a PNG there and return the path; without it, return the figure.
    :param title: the figure title (default the sample's token).
    :param extent: axis limits (x_min, x_max, y_min, y_max), the scene's map extent by default.
    """
    if isinstance(sample_or_batch_item, SceneSample):
        scene = _scene_of_sample(sample_or_batch_item)
        row = 0 if index is None else index
    else:
        batch, row = sample_or_batch_item
        scene = _scene_of_batch(batch, row)

    # a fixed layout: constrained layout would double the drawing time
    fig = Figure(figsize=(size, size), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.1, 0.155, 0.74, 0.78))
    handles = [Line2D([], [], color=LANE_COLOR, lw=1.4, label="lane nodes")]
    if prediction is not None and prediction.traversals is not None:
        _draw_traversals(ax, scene, as_numpy(prediction.traversals[row]).astype(np.int64))
        handles.append(Line2D([], [], color=TRAVERSAL_COLOR, lw=6, alpha=0.35, label="sampled traversals"))
    if scene.nodes:
        _draw_graph(ax, scene)
    handles += [
        Line2D([], [], color=SUCC_COLOR, lw=0, marker=">", markersize=5, label="successor edges"),
        Line2D([], [], color=PROX_COLOR, lw=0.9, ls=(0, (2, 2)), label="proximal edges"),
    ]
    _draw_agents(ax, scene)
    handles += [
        Line2D([], [], color=VEHICLE_COLOR, marker="s", markersize=5, lw=1.2, label="vehicles"),
        Line2D([], [], color=PEDESTRIAN_COLOR, marker="o", markersize=5, lw=1.2, label="pedestrians"),
    ]
    hist = scene.target[scene.target_mask, :2]
    ax.plot(*hist.T, color=TARGET_COLOR, lw=2.2, zorder=6)
    ax.scatter([0.0], [0.0], marker="^", s=70, color=TARGET_COLOR, edgecolors="white", zorder=9)
    gt = np.concatenate([[[0.0, 0.0]], scene.future])
    ax.plot(*gt.T, color=GT_COLOR, lw=1.6, ls="--", marker=".", markersize=4, zorder=6)
    handles += [
        Line2D([], [], color=TARGET_COLOR, marker="^", lw=2.2, label="target history"),
        Line2D([], [], color=GT_COLOR, ls="--", marker=".", lw=1.6, label="ground truth"),
    ]
    if prediction is not None:
        traj, probs = as_numpy(prediction.traj[row]), as_numpy(prediction.probs[row])
        _draw_modes(ax, fig, traj, probs)
        handles.append(Line2D([], [], color="#b12a90", lw=2.2, label=f"predicted modes (K={traj.shape[0]})"))

    x0, x1, y0, y1 = extent
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]  (target's left −, right +)")
    ax.set_ylabel("y [m]  (target's heading)")
    ax.grid(True, lw=0.3, alpha=0.4)
    ax.set_title(title if title is not None else scene.token, fontsize=9)
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=7, frameon=False, borderaxespad=0.3)
    if path is None:
        return fig
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


def _save_panels(
    fig: Figure, axes: np.ndarray, used: int, path: str | Path, title: str | None, fontsize: float
) -> Path:
    """Hide the panels past the first ``used``, title the figure, write it as a PNG at ``path``."""
    for ax in list(axes.flat)[used:]:
        ax.set_visible(False)
    if title:
        fig.suptitle(title, fontsize=fontsize)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


@_default_style
def plot_metrics_bars(
    results: Results,
    columns: Sequence[str],
    path: str | Path,
    title: str | None = None,
    labels: Mapping[str, str] | None = None,
    errors: Mapping[str, Mapping[str, float]] | None = None,
) -> Path:
    """One bar panel per metric, one bar per model (error bars: std over seeds), written as a PNG.

    :param results: model → metrics dict, list of dicts (seeds) or ``None`` (failed: left out).
    :param columns: the metric keys to chart, one panel each.
    :param errors: model → metric → error-bar half-height instead of the std (e.g. a 95 % interval).
    """
    stats = {m: s for m, s in summarize(results).items() if s is not None}
    models = list(stats)
    labels = labels or {}
    cols = min(4, max(1, len(columns)))
    rows = -(-len(columns) // cols)
    fig = Figure(figsize=(3.2 * cols, 0.9 + 2.6 * rows), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False)
    x = np.arange(len(models))
    palette = [f"C{i % 10}" for i in range(len(models))]
    for ax, key in zip(axes.flat, columns, strict=False):
        means = np.array([stats[m].get(key, (np.nan, 0.0, 0))[0] for m in models])
        stds = np.array([stats[m].get(key, (np.nan, 0.0, 0))[1] for m in models])
        if errors is not None:
            stds = np.array([errors.get(m, {}).get(key, np.nan) for m in models])
        seeds = np.array([stats[m].get(key, (np.nan, 0.0, 0))[2] for m in models])
        bars = ax.bar(x, means, color=palette)
        ax.bar_label(bars, fmt="%.3g", fontsize=6, padding=2)
        several = (seeds > 1) & np.isfinite(stds)
        if several.any():
            ax.errorbar(
                x[several], means[several], yerr=stds[several], fmt="none", ecolor="black", capsize=3, lw=1
            )
        ax.set_title(labels.get(key, key), fontsize=9)
        ax.set_xticks(x, models, rotation=35, ha="right", fontsize=7)
        ax.tick_params(axis="y", labelsize=7)
        ax.grid(True, axis="y", lw=0.3, alpha=0.5)
    return _save_panels(fig, axes, len(columns), path, title, fontsize=10)


@_default_style
def plot_differences(
    diffs: Mapping[str, Mapping[str, tuple[float | None, float | None, float | None, float | None]]],
    columns: Sequence[str],
    path: str | Path,
    title: str | None = None,
) -> Path:
    """One panel per metric: each row's difference from a reference, its interval, the paper's as an x.

    :param diffs: row label → metric → (estimate, low, high, the paper's difference or ``None``); a
        difference without an interval (``None`` bounds) is left out.
    """
    rows = list(diffs)
    cols = min(4, max(1, len(columns)))
    nrows = -(-len(columns) // cols)
    fig = Figure(figsize=(3.2 * cols, 0.9 + (0.5 + 0.28 * len(rows)) * nrows), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, cols, squeeze=False)
    y = np.arange(len(rows))[::-1]
    for ax, key in zip(axes.flat, columns, strict=False):
        for yi, row in zip(y, rows, strict=True):
            d = diffs[row].get(key)
            if d is None or None in d[:3]:  # not measured, or no interval (nothing to measure it by)
                continue
            est, lo, hi, paper = d
            decided = lo > 0 or hi < 0
            ax.errorbar(
                [est],
                [yi],
                xerr=[[est - lo], [hi - est]],
                fmt="o",
                ms=3,
                capsize=2,
                lw=1,
                color="C3" if decided else "C0",
            )
            if paper is not None:
                ax.plot([paper], [yi], "x", color="black", ms=4)
        ax.axvline(0.0, color="grey", lw=0.6)
        ax.set_title(key, fontsize=9)
        ax.set_yticks(y, rows, fontsize=7)
        ax.tick_params(axis="x", labelsize=7)
        ax.grid(True, axis="x", lw=0.3, alpha=0.5)
    return _save_panels(fig, axes, len(columns), path, title, fontsize=9)


#: validation metrics drawn beside the losses on a learning-curve figure, when logged.
CURVE_METRICS = ("val_minADE_10", "val_minADE_5", "val_MissRate_2_10", "val_OffRoadRate")


@_default_style
def plot_learning_curves(history: Sequence[Mapping[str, float]], path: str | Path, title: str = "") -> Path:
    """Training losses and validation metrics per epoch (one panel each), the stage switch marked.

    :param history: one record per epoch, as ``log.jsonl`` holds them (``epoch``, ``stage``,
        ``train_<loss>``, ``val_<metric>``).
    """
    epochs = np.array([h["epoch"] for h in history])
    losses = sorted({k for h in history for k in h if k.startswith("train_") and k != "train_seconds"})
    metrics = [m for m in CURVE_METRICS if any(m in h for h in history)]
    panels = [*losses, *metrics]
    cols = min(3, max(1, len(panels)))
    rows = -(-len(panels) // cols)
    fig = Figure(figsize=(3.4 * cols, 0.8 + 2.5 * rows), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False)
    switch = next((h["epoch"] for h in history if h.get("stage") == "finetune"), None)
    for ax, key in zip(axes.flat, panels, strict=False):
        values = np.array([h.get(key, np.nan) for h in history], float)
        ax.plot(epochs, values, marker="o", ms=3, lw=1.2, color="C0" if key.startswith("train_") else "C1")
        if key.startswith("val_") and np.isfinite(values).any():
            best = int(np.nanargmin(values))
            ax.plot(
                epochs[best], values[best], marker="*", ms=9, color="C3", label=f"best {values[best]:.3g}"
            )
            ax.legend(fontsize=7, loc="upper right")
        if switch is not None and switch > epochs.min():
            ax.axvline(switch - 0.5, color="grey", lw=0.8, ls="--")
        ax.set_title(key.replace("train_", "train ").replace("val_", "val "), fontsize=9)
        ax.set_xlabel("epoch", fontsize=7)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.tick_params(labelsize=7)
        ax.grid(True, lw=0.3, alpha=0.5)
    title = title or "learning curves (dashed: pre-training → fine-tuning)"
    return _save_panels(fig, axes, len(panels), path, title, fontsize=10)


@_default_style
def plot_validation_curves(
    curves: Mapping[str, Sequence[tuple[int, Sequence[float], int | None, int]]],
    path: str | Path,
    metric: str,
    title: str = "",
) -> Path:
    """One panel per model: the selection metric per epoch of each seed, its selected epoch starred.

    :param curves: model label → one ``(seed, values per epoch, first fine-tuning epoch or None,
        selected epoch)`` per seed.
    """
    labels = list(curves)
    cols = min(4, max(1, len(labels)))
    rows = -(-len(labels) // cols)
    fig = Figure(figsize=(3.0 * cols, 0.8 + 2.3 * rows), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax, label in zip(axes.flat, labels, strict=False):
        for i, (seed, values, switch, best) in enumerate(curves[label]):
            y = np.asarray(values, float)
            ax.plot(np.arange(len(y)), y, lw=1.0, color=f"C{i % 10}", label=f"seed {seed}")
            if 0 <= best < len(y):
                ax.plot([best], [y[best]], marker="*", ms=8, color=f"C{i % 10}")
            if switch:
                ax.axvline(switch - 0.5, color="grey", lw=0.6, ls="--")
        ax.set_title(label, fontsize=8)
        ax.set_xlabel("epoch", fontsize=7)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.tick_params(labelsize=7)
        ax.grid(True, lw=0.3, alpha=0.5)
    for ax in axes[:, 0]:
        ax.set_ylabel(metric, fontsize=7)
    axes.flat[0].legend(fontsize=6, loc="upper right")
    title = title or f"validation {metric} per epoch (*: selected epoch; dashed: pre-training → fine-tuning)"
    return _save_panels(fig, axes, len(labels), path, title, fontsize=9)
