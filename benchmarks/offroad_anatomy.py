"""Why a sampling decoder's modes go off the road: the raw samples against the K cluster centres, and
what the off-road samples have in common.

Scores a run's ``best.pt`` on a cache with the same batches and generators as ``predzoo evaluate``:

- every target: the off-road rate (the devkit's test, all K modes) of the cluster means, of each
  cluster's medoid (its member nearest the mean: a trajectory actually sampled) and of the ground truth;
- every ``--every``-th batch: the off-road rate of all S raw samples, the share of off-road members in
  off-road and on-road modes, and, for on- and off-road samples, the largest distance of their points to
  the nearest lane pose and to the poses of their own traversal, whether the traversal starts at the
  ground truth's first node, its length, and |z| (PGP decoders);
- with ``--oracle``: the same model decoding along the ground-truth traversal (teacher forcing in eval
  mode), and the cross-track distance of those samples to the ground-truth path by horizon.

    python benchmarks/offroad_anatomy.py --run runs/gat2-pgp-seed0 \\
        --cache data/cache/<dataroot>/val-<digest> --dataroot data/sumo-town-quick-seed0 --oracle
"""

from __future__ import annotations

import argparse
import itertools
import sys

import numpy as np
import torch
from scipy.spatial import cKDTree

from predzoo.checkpoints import load_model
from predzoo.commands.evaluate import decoder_options
from predzoo.data.dataset import CacheDataset, make_loader
from predzoo.evaluation.maps import EvalMaps, local_to_global
from predzoo.evaluation.metrics import offroad_modes
from predzoo.seeding import EVAL_EPOCH, step_generator


def medoids(samples: np.ndarray, traj: np.ndarray, sample_modes: np.ndarray) -> np.ndarray:
    """(B, K, F, 2): each mode's member nearest its centre (the centre itself for an empty mode)."""
    out = traj.copy()
    for b in range(traj.shape[0]):
        for k in range(traj.shape[1]):
            members = np.flatnonzero(sample_modes[b] == k)
            if members.size:
                d = ((samples[b, members] - traj[b, k]) ** 2).sum((-1, -2))
                out[b, k] = samples[b, members[d.argmin()]]
    return out


def worst_distance(points: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(S,) the largest distance of each trajectory's points (S, F, 2) to the nearest of ``poses``."""
    if len(poses) == 0:
        return np.full(points.shape[0], np.inf)
    d, _ = cKDTree(poses).query(points.reshape(-1, 2))
    return d.reshape(points.shape[0], -1).max(-1)


def quartiles(x: np.ndarray) -> str:
    return "/".join(f"{v:.2f}" for v in np.percentile(x, [25, 50, 75])) if x.size else "–"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", required=True)
    parser.add_argument("--cache", required=True)
    parser.add_argument("--dataroot", required=True)
    parser.add_argument("--every", type=int, default=3, help="score the raw samples of every n-th batch")
    parser.add_argument("--oracle", action="store_true", help="also decode along the ground-truth traversal")
    parser.add_argument("--decoder-option", action="append", default=[], metavar="NAME=VALUE")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    model, ckpt = load_model(args.run, decoder_options=decoder_options(args.decoder_option))
    seed = ckpt["run"]["seed"]
    dataset = CacheDataset(args.cache)
    maps = EvalMaps(args.dataroot, dataset.config)

    # |z| of every sample: the PGP decoder draws it through its module's latent_samples
    module = sys.modules[type(model.decoder).__module__]
    drawn: list[torch.Tensor] = []
    if hasattr(module, "latent_samples"):
        draw = module.latent_samples

        def recording(*a, **kw):
            z = draw(*a, **kw)
            drawn.append(z)
            return z

        module.latent_samples = recording

    modes, meds, truth = [], [], []
    raw: dict[str, list[np.ndarray]] = {
        k: []
        for k in ("off", "lane", "route", "route_off", "start_gt", "length", "z", "member_off", "mode_off")
    }
    for i, batch in enumerate(make_loader(dataset, 32)):
        drawn.clear()
        pred = model.predict(batch, generator=step_generator(seed, EVAL_EPOCH, i))
        samples, traj = pred.samples.numpy(), pred.traj.numpy()
        which = pred.aux["sample_modes"].numpy()
        origin, names = batch.origin.numpy(), np.asarray(batch.map_names)
        med = medoids(samples, traj, which)
        off = np.zeros(traj.shape[:2], bool)
        med_off = np.zeros(traj.shape[:2], bool)
        gt_off = np.zeros(batch.size, bool)
        for name in sorted(set(batch.map_names)):
            rows, raster = np.flatnonzero(names == name), maps.drivable_raster(name)
            off[rows] = offroad_modes(local_to_global(traj[rows], origin[rows]), raster)
            med_off[rows] = offroad_modes(local_to_global(med[rows], origin[rows]), raster)
            gt = batch.target_future.numpy()[rows][:, None]
            gt_off[rows] = offroad_modes(local_to_global(gt, origin[rows]), raster)[:, 0]
        modes.append(off)
        meds.append(med_off)
        truth.append(gt_off)
        if i % args.every:
            continue
        xy, pose_mask = batch.node_feats.numpy()[..., :2], batch.node_pose_mask.numpy()
        trav = pred.traversals.numpy() if pred.traversals is not None else None
        gt_first = batch.gt_node_seq.numpy()[:, 0] if batch.gt_node_seq.shape[1] else np.full(batch.size, -1)
        for b in range(batch.size):
            raster = maps.drivable_raster(batch.map_names[b])
            s_off = offroad_modes(local_to_global(samples[b][None], origin[b : b + 1]), raster)[0]
            raw["off"].append(s_off)
            raw["lane"].append(worst_distance(samples[b], xy[b][pose_mask[b]]))
            raw["member_off"].append(np.array([s_off[which[b] == k].mean() for k in range(traj.shape[1])]))
            raw["mode_off"].append(off[b])
            if drawn:
                raw["z"].append(np.linalg.norm(drawn[-1][b].numpy(), axis=-1))
            if trav is None:
                continue
            raw["start_gt"].append(trav[b, :, 0] == gt_first[b])
            raw["length"].append((trav[b] >= 0).sum(-1))
            route = np.zeros(len(s_off))
            route_off = np.zeros(len(s_off), bool)
            rows, inverse = np.unique(trav[b], axis=0, return_inverse=True)
            for u, row in enumerate(rows):
                nodes = row[row >= 0]
                poses = (
                    np.concatenate([xy[b, n][pose_mask[b, n]] for n in nodes]) if nodes.size else xy[b, :0, 0]
                )
                members = np.flatnonzero(inverse.reshape(-1) == u)
                route[members] = worst_distance(samples[b, members], poses)
                glob = local_to_global(poses[None], origin[b : b + 1])[0]
                route_off[members] = bool((~raster.drivable(glob[:, 0], glob[:, 1])).any())
            raw["route"].append(route)
            raw["route_off"].append(route_off)

    off, med_off, gt_off = np.concatenate(modes), np.concatenate(meds), np.concatenate(truth)
    print(f"{off.shape[0]} targets, {off.shape[1]} modes")
    print(
        f"OffRoadRate cluster means {off.mean():.3f}; medoids {med_off.mean():.3f}; ground truth {gt_off.mean():.3f}"
    )
    print("  by rank, means:  ", " ".join(f"{v:.3f}" for v in off.mean(0)))
    print("  by rank, medoids:", " ".join(f"{v:.3f}" for v in med_off.mean(0)))
    r = {k: np.stack(v) for k, v in raw.items() if v}
    s_off = r["off"]
    print(f"raw samples ({s_off.shape[0]} targets x {s_off.shape[1]}): off-road {s_off.mean():.3f}")
    mo, mm = r["mode_off"], r["member_off"]
    print(
        f"share of off-road members: in off-road modes {np.nanmean(mm[mo]):.3f}, in on-road modes "
        f"{np.nanmean(mm[~mo]):.3f}; off-road modes with a minority of off-road members "
        f"{np.nanmean(mm[mo] < 0.5):.3f}"
    )
    print(
        f"worst distance to the nearest lane pose (m, quartiles): on {quartiles(r['lane'][~s_off])}, off {quartiles(r['lane'][s_off])}"
    )
    if "route" in r:
        print(
            f"worst distance to the own traversal's poses (m, quartiles): on {quartiles(r['route'][~s_off])}, off {quartiles(r['route'][s_off])}"
        )
        print(f"traversals with a pose off the drivable area: {r['route_off'].mean():.4f}")
        sg = r["start_gt"]
        print(
            f"start node = ground truth's first node: {sg.mean():.3f} of samples; off-road {s_off[sg].mean():.3f} there, {s_off[~sg].mean():.3f} elsewhere"
        )
        length = r["length"]
        print(
            "by traversal length (nodes): "
            + "; ".join(
                f"{n}: {(length == n).mean():.3f} of samples, off {s_off[length == n].mean():.3f}"
                for n in range(1, 7)
                if (length == n).any()
            )
        )
    if "z" in r:
        z = r["z"]
        bins = np.quantile(z, [0, 0.25, 0.5, 0.75, 1.0])
        cells = [(z >= lo) & (z <= hi) for lo, hi in itertools.pairwise(bins)]
        print("off-road by |z| quartile: " + " ".join(f"{s_off[c].mean():.3f}" for c in cells))

    if args.oracle:
        oracle(model, dataset, maps, seed, args.every)


def oracle(model, dataset, maps, seed: int, every: int) -> None:
    """Decode along the ground-truth traversal: does the decoder follow even the right route?"""
    from predzoo.evaluation.metrics import MetricAccumulator

    acc = MetricAccumulator(maps=maps)
    s_off, cross = [], []
    model.eval()
    for i, batch in enumerate(make_loader(dataset, 32)):
        with torch.no_grad():
            pred = model(batch, generator=step_generator(seed, EVAL_EPOCH, i), teacher_forcing=True)
        acc.update(pred, batch)
        if i % every:
            continue
        fut = batch.target_future.numpy()
        for b in range(batch.size):
            path = np.concatenate([[[0.0, 0.0]], fut[b]])
            if (batch.gt_node_seq[b] >= 0).sum() == 0 or np.linalg.norm(path[-1]) < 10:
                continue  # no ground-truth traversal, or a target that hardly moves
            q = np.linspace(0, len(fut[b]), 100 * len(fut[b]) + 1)
            grid = np.arange(len(path))
            dense = np.stack([np.interp(q, grid, path[:, 0]), np.interp(q, grid, path[:, 1])], -1)
            s = pred.samples[b].numpy()
            cross.append(cKDTree(dense).query(s.reshape(-1, 2))[0].reshape(s.shape[:2]))
            raster = maps.drivable_raster(batch.map_names[b])
            s_off.append(offroad_modes(local_to_global(s[None], batch.origin.numpy()[b : b + 1]), raster)[0])
    m = acc.compute()
    print(
        "decoding along the ground-truth traversal: "
        + ", ".join(f"{k} {m[k]:.3f}" for k in ("OffRoadRate", "minADE_5", "minADE_10", "MissRate_2_10"))
    )
    off, ct = np.concatenate(s_off), np.concatenate(cross)
    print(f"  its raw samples (moving targets): off-road {off.mean():.3f}")
    for t in (1, 3, 7, 11):
        print(
            f"  cross-track distance to the ground-truth path at {(t + 1) / 2:.0f} s (median, m): "
            f"on-road samples {np.median(ct[~off, t]):.2f}, off-road {np.median(ct[off, t]):.2f}"
        )


if __name__ == "__main__":
    main()
