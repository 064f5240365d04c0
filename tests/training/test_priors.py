"""Priors learned from the training split: fitted once per recipe, cached by digest, refitted when the
cached file is unreadable or stale, carried by checkpoints, and never refitted on resume."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from predzoo.checkpoints import BEST, LAST, load_checkpoint
from predzoo.data.dataset import CacheDataset
from predzoo.registry import build_predictor
from predzoo.run_config import RunConfig
from predzoo.training.priors import PRIORS_DIR, fit_training_priors, priors_digest, training_futures
from predzoo.training.trainer import train

HEADS = ("multipath", "covernet", "mtr")
#: the buffer each head learns (what checkpoints must carry)
PRIOR_BUFFER = {"multipath": "anchors", "covernet": "trajectory_set", "mtr": "intention_points"}


@pytest.fixture()
def train_cache(fixture_caches, tmp_path):
    """A private copy of the fixture's training cache: these tests write priors beside it."""
    return shutil.copytree(fixture_caches[0], tmp_path / "train")


def decoder(name: str, **options):
    torch.manual_seed(0)
    return build_predictor("gat2", name, **options).decoder


def test_fitted_once_then_read_back_by_digest(train_cache, monkeypatch):
    data = CacheDataset(train_cache)
    first = decoder("multipath", num_anchors=12)
    path = fit_training_priors(first, data, 40, seed=3)
    assert path is not None and path.parent == train_cache / PRIORS_DIR and path.is_file()
    assert path.name == f"multipath-{priors_digest(first, data, 40, 3)}.npz"
    anchors = first.anchors.clone()
    assert anchors.abs().sum() > 0

    second = decoder("multipath", num_anchors=12)

    def no_fit(*args, **kwargs):
        raise AssertionError("the cached priors should have been read, not fitted again")

    monkeypatch.setattr(type(second), "fit_priors", no_fit)
    assert fit_training_priors(second, data, 40, seed=3) == path
    torch.testing.assert_close(second.anchors, anchors, rtol=0, atol=0)
    # another seed, count or config is another recipe: another file
    monkeypatch.undo()
    other = decoder("multipath", num_anchors=12)
    assert fit_training_priors(other, data, 40, seed=4) != path
    assert len(list((train_cache / PRIORS_DIR).glob("*.npz"))) == 2


@pytest.mark.parametrize("damage", ["garbage", "wrong shape"])
def test_an_unreadable_or_stale_cached_file_is_fitted_again(train_cache, damage):
    data = CacheDataset(train_cache)
    fresh = decoder("multipath", num_anchors=12)
    path = fit_training_priors(fresh, data, 40, seed=0)
    expected = fresh.anchors.clone()
    if damage == "garbage":
        path.write_bytes(b"not a zip file at all")
    else:
        np.savez(path, anchors=np.zeros((3, 12, 2), np.float32))
    again = decoder("multipath", num_anchors=12)
    assert fit_training_priors(again, data, 40, seed=0) == path
    torch.testing.assert_close(again.anchors, expected, rtol=0, atol=0)
    with np.load(path, allow_pickle=False) as z:  # rewritten with the good priors
        assert z["anchors"].shape == (12, 12, 2)


def test_flipped_training_sees_mirrored_futures(train_cache):
    plain, flipped = CacheDataset(train_cache), CacheDataset(train_cache, flip_prob=0.5)
    futures = training_futures(plain, 10)
    both = training_futures(flipped, 10, mirrored=True)
    assert both.shape == (20, *futures.shape[1:])
    np.testing.assert_array_equal(both[:10], futures)
    np.testing.assert_array_equal(both[10:, :, 0], -futures[:, :, 0])
    np.testing.assert_array_equal(both[10:, :, 1], futures[:, :, 1])
    head = decoder("multipath", num_anchors=12)
    assert priors_digest(head, plain, 10, 0) != priors_digest(head, flipped, 10, 0)


@pytest.mark.parametrize("head", HEADS)
def test_a_tiny_run_trains_each_head_with_its_priors_and_resume_keeps_them(head, fixture_caches, tmp_path):
    train_dir = shutil.copytree(fixture_caches[0], tmp_path / "train")
    run = RunConfig(
        encoder="gat2",
        decoder=head,
        pretrain_epochs=1,
        finetune_epochs=1,
        batch_size=16,
        train_limit=48,
        val_limit=32,
    )
    out = tmp_path / "run"
    result = train(run, train_dir, fixture_caches[1], out)
    assert np.isfinite(result.best_metric)
    buffer = PRIOR_BUFFER[head]
    stored = load_checkpoint(out / BEST)["model"][f"decoder.{buffer}"]
    fitted = next((train_dir / PRIORS_DIR).glob(f"{head}-*.npz"))
    with np.load(fitted, allow_pickle=False) as z:
        np.testing.assert_array_equal(stored.numpy(), z[buffer])  # the checkpoint carries the fit
    # a resumed run takes its priors from its checkpoint: the cached file is not even read
    fitted.write_bytes(b"damaged after the first run")
    train(run, train_dir, fixture_caches[1], out, resume=True)
    resumed = load_checkpoint(out / LAST)["model"][f"decoder.{buffer}"]
    torch.testing.assert_close(resumed, stored, rtol=0, atol=0)
    assert fitted.read_bytes() == b"damaged after the first run"
