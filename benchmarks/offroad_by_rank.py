"""Off-road rate (the devkit's definition) by mode rank, against the ground truth and constant velocity.

Where does a run's OffRoadRate come from: its likeliest modes or the small clusters at the tail? Scores
every ``--every``-th target of a cache with a run's ``best.pt``::

    python benchmarks/offroad_by_rank.py --run runs/gat2-pgp-seed0 \
        --cache data/cache/<dataroot>/val-<digest> --dataroot data/sumo-town-quick-seed0
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from predzoo.checkpoints import load_model
from predzoo.data.dataset import CacheDataset, make_loader
from predzoo.evaluation.baselines import constant_velocity
from predzoo.evaluation.maps import EvalMaps, local_to_global
from predzoo.evaluation.metrics import offroad_modes


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", required=True)
    parser.add_argument("--cache", required=True)
    parser.add_argument("--dataroot", required=True)
    parser.add_argument("--every", type=int, default=4)
    args = parser.parse_args(argv)
    torch.set_num_threads(2)
    model, _ = load_model(args.run)
    dataset = CacheDataset(args.cache)
    maps = EvalMaps(args.dataroot, dataset.config)
    subset = torch.utils.data.Subset(dataset, list(range(0, len(dataset), args.every)))
    found: dict[str, list[np.ndarray]] = {
        "model": [],
        "ground truth": [],
        "constant velocity": [],
        "probs": [],
    }
    generator = torch.Generator().manual_seed(0)
    for batch in make_loader(subset, 32):
        pred = model.predict(batch, generator=generator)
        origin, names = batch.origin.numpy(), np.asarray(batch.map_names)
        trajs = {
            "model": pred.traj.numpy(),
            "ground truth": batch.target_future.numpy()[:, None],
            "constant velocity": constant_velocity(batch).traj.numpy(),
        }
        for name in sorted(set(batch.map_names)):
            rows, raster = np.flatnonzero(names == name), maps.drivable_raster(name)
            for key, traj in trajs.items():
                found[key].append(offroad_modes(local_to_global(traj[rows], origin[rows]), raster))
        found["probs"].append(pred.probs.numpy())
    by_rank = np.concatenate(found["model"])
    print(f"{by_rank.shape[0]} targets")
    print("off-road by mode rank:", " ".join(f"{v:.3f}" for v in by_rank.mean(0)))
    print("mean probability by rank:", " ".join(f"{v:.3f}" for v in np.concatenate(found["probs"]).mean(0)))
    for key in ("model", "ground truth", "constant velocity"):
        print(f"OffRoadRate {key}: {np.concatenate(found[key]).mean():.3f}")


if __name__ == "__main__":
    main()
