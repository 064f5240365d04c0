"""Per-batch padding: shapes, masks, flat edge indices and the flip augmentation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from predzoo.data.batch import PROXIMAL, SUCCESSOR, collate, flip_horizontal
from predzoo.geometry import wrap_angle
from predzoo.schema import END
from predzoo.testing import random_batch_samples


@pytest.fixture
def samples():
    out = random_batch_samples(seed=3, size=5, num_agents=4)
    out[2] = random_batch_samples(seed=4, size=1, num_agents=0, depth=2)[0]
    return out


def test_collate_pads_to_the_batch_maximum(samples):
    batch = collate(samples)
    n_max = max(s.num_nodes for s in samples)
    a_max = max(s.num_agents for s in samples)
    assert batch.node_feats.shape == (5, n_max, 20, 5)
    assert batch.agent_hist.shape == (5, a_max, 5, 6)
    for i, s in enumerate(samples):
        assert batch.node_mask[i].sum() == s.num_nodes
        assert batch.node_pose_mask[i].sum() == s.node_poses.shape[0]
        assert batch.agent_mask[i].sum() == (s.agent_hist_mask.any(1)).sum()
        # every real pose lands in its node's row, in order, its yaw made relative to the target's heading
        # (π/2 in the agent frame → 0); padding stays zero
        offsets = s.node_offsets()
        for n in range(s.num_nodes):
            k = s.node_lengths[n]
            want = s.node_poses[offsets[n] : offsets[n + 1]].copy()
            want[:, 2] = wrap_angle(want[:, 2] - np.pi / 2)
            np.testing.assert_allclose(batch.node_feats[i, n, :k].numpy(), want, atol=1e-6)
            got = batch.node_feats[i, n, :k, 2].numpy()
            assert ((got > -np.pi - 1e-6) & (got <= np.pi + 1e-6)).all()
            assert not batch.node_pose_mask[i, n, k:].any()
        assert not batch.node_feats[i, s.num_nodes :].any()
        assert not batch.agent_hist[i, s.num_agents :].any()


def test_edges_are_flat_indices_that_never_cross_samples(samples):
    batch = collate(samples)
    n = batch.max_nodes
    src, dst = batch.edge_index
    assert torch.equal(src // n, dst // n), "an edge joins two samples"
    assert batch.node_mask.reshape(-1)[src].all() and batch.node_mask.reshape(-1)[dst].all()
    expected = sum(len(s.succ_edges) + len(s.prox_edges) for s in samples)
    assert batch.edge_index.shape == (2, expected)
    assert set(batch.edge_type.tolist()) <= {SUCCESSOR, PROXIMAL}
    # the successor edges of sample 1 come back exactly
    s1 = samples[1]
    mask = (src // n == 1) & (batch.edge_type == SUCCESSOR)
    got = torch.stack([src[mask] - n, dst[mask] - n], 1).numpy()
    np.testing.assert_array_equal(got, s1.succ_edges)


def test_agent_node_mask_and_gt(samples):
    batch = collate(samples)
    for i, s in enumerate(samples):
        assert batch.agent_node_mask[i].sum() == len(s.agent_node_pairs)
        for node, agent in s.agent_node_pairs:
            assert batch.agent_node_mask[i, node, agent]
        seq = batch.gt_node_seq[i]
        np.testing.assert_array_equal(seq[seq >= 0].numpy(), s.gt_node_seq)
        assert batch.start_node_mask[i, s.start_nodes].all()
    ends = batch.gt_edges[batch.gt_edges[:, 2] == END]
    assert sorted(ends[:, 0].tolist()) == list(range(len(samples))), "one terminal edge per sample"


def test_collate_rejects_an_empty_batch():
    with pytest.raises(ValueError, match="at least one"):
        collate([])


def test_flip_mirrors_positions_headings_and_yaw_rates(samples):
    s = samples[0]
    f = flip_horizontal(s)
    f.validate()
    np.testing.assert_allclose(f.target_future[:, 0], -s.target_future[:, 0])
    np.testing.assert_allclose(f.target_future[:, 1], s.target_future[:, 1])
    np.testing.assert_allclose(f.agent_hist[..., 4], -s.agent_hist[..., 4])
    # a pose heading up-left (yaw 3π/4) mirrors to up-right (π/4)
    heading = np.stack([np.cos(s.node_poses[:, 2]), np.sin(s.node_poses[:, 2])], 1)
    mirrored = np.stack([np.cos(f.node_poses[:, 2]), np.sin(f.node_poses[:, 2])], 1)
    np.testing.assert_allclose(mirrored, heading * [-1, 1], atol=1e-5)
    np.testing.assert_array_equal(flip_horizontal(f).node_poses[:, :2], s.node_poses[:, :2])
    assert f.succ_edges is s.succ_edges  # the graph itself is unchanged


def test_a_flipped_sample_gives_the_negated_relative_lane_yaw(samples):
    from predzoo.data.batch import flip_horizontal

    s = samples[0]
    plain, flipped = collate([s]), collate([flip_horizontal(s)])
    mask = plain.node_pose_mask[0]
    yaw, mirrored = plain.node_feats[0, ..., 2][mask], flipped.node_feats[0, ..., 2][mask]
    # mirrored about the heading: relative yaw changes sign (up to the wrap at ±π)
    assert torch.allclose(
        torch.remainder(yaw + mirrored + np.pi, 2 * np.pi) - np.pi, torch.zeros_like(yaw), atol=1e-5
    )
