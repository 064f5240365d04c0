"""The packed GRU scan (``predzoo.model.gru``) against ``nn.GRU``.

``SequenceEncoder.padded`` runs ``nn.GRU`` over each sequence's valid steps moved to the front (what the
encoder did before the scan, and what it still does on CUDA); ``SequenceEncoder.packed`` steps only the
running rows and back-propagates by hand. Both must give the same encodings (1e-5) and the same gradients
for every parameter and the input (1e-4), with and without autograd, on random masks, on the fixture
dataroot's batches, and on the edge cases: all steps valid, a single step, no valid step at all, and a
batch where every sequence has the same length.
"""

from __future__ import annotations

import pytest
import torch

from predzoo.data.batch import collate
from predzoo.model.encoder import SequenceEncoder
from predzoo.model.gru import _GRUScan, gru_last_state
from predzoo.testing import random_batch_samples

TOL_OUT = {"atol": 1e-5, "rtol": 1e-5}
TOL_GRAD = {"atol": 1e-4, "rtol": 1e-4}


def _run(enc: SequenceEncoder, path: str, x: torch.Tensor, mask: torch.Tensor, weight: torch.Tensor):
    enc.zero_grad(set_to_none=True)
    x = x.detach().clone().requires_grad_()
    out = getattr(enc, path)(x.view(-1, *x.shape[-2:]), mask.view(-1, mask.shape[-1]))
    (out * weight).sum().backward()
    return out.detach(), [p.grad for p in enc.parameters()] + [x.grad]


def assert_equivalent(enc: SequenceEncoder, x: torch.Tensor, mask: torch.Tensor) -> None:
    weight = torch.randn(x.shape[0], enc.gru.hidden_size, generator=torch.Generator().manual_seed(3))
    fast, fast_grads = _run(enc, "packed", x, mask, weight)
    ref, ref_grads = _run(enc, "padded", x, mask, weight)
    torch.testing.assert_close(fast, ref, **TOL_OUT)
    for a, b in zip(fast_grads, ref_grads, strict=True):
        torch.testing.assert_close(a, b, **TOL_GRAD)
    with torch.no_grad():  # the inference path keeps nothing for backward and must agree too
        torch.testing.assert_close(enc.packed(x, mask), ref, **TOL_OUT)
    assert torch.count_nonzero(fast[~mask.any(-1)]) == 0


@pytest.mark.parametrize("seed", range(4))
def test_random_masks(seed):
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    enc = SequenceEncoder(5, 16, 32)
    x = torch.randn(57, 17, 5, generator=g)
    mask = torch.rand(57, 17, generator=g) < torch.rand(57, 1, generator=g)  # lengths 0 to 17, gaps
    assert_equivalent(enc, x, mask)


@pytest.mark.parametrize(
    "mask",
    [
        torch.ones(6, 4, dtype=torch.bool),  # all valid, equal lengths: every step runs every row
        torch.eye(6, 4, dtype=torch.bool),  # one valid step each (and rows with none)
        torch.zeros(6, 4, dtype=torch.bool).index_fill_(1, torch.tensor([2]), True),  # a single step
    ],
    ids=["full", "one-step-or-none", "single-step"],
)
def test_edge_masks(mask):
    torch.manual_seed(0)
    enc = SequenceEncoder(3, 4, 5)
    assert_equivalent(enc, torch.randn(*mask.shape, 3), mask)


def test_no_valid_step_gives_zeros_that_no_weight_takes_part_in():
    enc = SequenceEncoder(3, 4, 5)
    out = enc.packed(torch.randn(4, 6, 3), torch.zeros(4, 6, dtype=torch.bool))
    assert torch.equal(out, torch.zeros(4, 5))
    assert not out.requires_grad  # no weight took part: nothing to back-propagate


def test_float64_gradcheck_of_the_scan_with_unequal_lengths():
    """The hand-written backward against finite differences, for the input and every weight."""
    torch.manual_seed(0)
    gru = torch.nn.GRU(3, 4).double()
    sizes = [5, 3, 3, 2, 1]  # five sequences of lengths 5, 4, 3, 1, 1
    x = torch.randn(sum(sizes), 3, dtype=torch.double, requires_grad=True)
    weights = [gru.weight_ih_l0, gru.bias_ih_l0, gru.weight_hh_l0, gru.bias_hh_l0]

    def scan(x, *w):
        for p, value in zip(weights, w, strict=True):
            p.data = value
        return _GRUScan.apply(x, sizes, *w)

    inputs = (x, *(w.detach().clone().requires_grad_() for w in weights))
    assert torch.autograd.gradcheck(scan, inputs)


def test_gradients_reach_the_weights_when_the_input_needs_none():
    torch.manual_seed(1)
    enc = SequenceEncoder(3, 4, 5)
    x, mask = torch.randn(7, 6, 3), torch.rand(7, 6) < 0.7
    enc.packed(x, mask).sum().backward()
    fast = [p.grad.clone() for p in enc.parameters()]
    enc.zero_grad()
    enc.padded(x, mask).sum().backward()
    for a, b in zip(fast, [p.grad for p in enc.parameters()], strict=True):
        torch.testing.assert_close(a, b, **TOL_GRAD)


def test_fixture_batch_sequences():
    """Lane nodes, agents and the target of a collated batch: the encoder's three real inputs."""
    torch.manual_seed(0)
    batch = collate(random_batch_samples(0, 6, num_agents=5, depth=3))
    for x, mask in (
        (batch.node_feats, batch.node_pose_mask),
        (batch.agent_hist, batch.agent_hist_mask),
        (batch.target_hist, batch.target_hist_mask),
    ):
        enc = SequenceEncoder(x.shape[-1], 16, 32)
        assert_equivalent(enc, x.reshape(-1, *x.shape[-2:]), mask.reshape(-1, mask.shape[-1]))


def test_packed_layout_matches_pack_padded_sequence():
    """The scan's input layout is ``PackedSequence``'s: ``nn.GRU`` on the same packed data agrees."""
    torch.manual_seed(0)
    gru = torch.nn.GRU(4, 6)
    lengths = torch.tensor([5, 5, 3, 2, 1])
    x = torch.randn(5, 5, 4)
    packed = torch.nn.utils.rnn.pack_padded_sequence(x, lengths, batch_first=True)
    _, h = gru(packed)
    ours = gru_last_state(packed.data, packed.batch_sizes.tolist(), gru)
    torch.testing.assert_close(ours, h[0], **TOL_OUT)


def test_the_scan_runs_on_another_device_than_the_cpu():
    """No CPU-only constant in the scan: with gradients, on the ``meta`` device (shapes only), it runs."""
    gru = torch.nn.GRU(3, 4).to("meta")
    x = torch.randn(9, 3, device="meta", requires_grad=True)
    out = gru_last_state(x, [4, 3, 2], gru)
    assert out.shape == (4, 4) and out.device.type == "meta"
    with torch.no_grad():
        assert gru_last_state(x, [4, 3, 2], gru).device.type == "meta"
