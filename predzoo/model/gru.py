"""A GRU scan over packed sequences that returns only the last hidden state, with a hand-written backward.

The encoder needs one number per sequence, the GRU state after its last valid step, of thousands of
short sequences (≈ 2,900 lane nodes of up to 17 poses in a batch of 32 SUMO-town targets). On the CPU,
``nn.GRU`` steps every padded position and autograd records a dozen small kernels per time step, so
its backward was the largest single cost of a training step. This scan

- steps only the rows still running (sequences sorted longest first, time-major and packed, the
  layout of :class:`torch.nn.utils.rnn.PackedSequence`), so padding costs nothing;
- makes each step's input projection itself, so no ``(rows × 3H)`` tensor of projections or of their
  gradients is ever allocated (on the CPU, fresh pages of that size cost more than the products);
- keeps per step just the gates and gate derivatives the backward needs, and back-propagates through
  time in one loop, accumulating the weight gradients step by step.

The arithmetic is ``nn.GRU``'s (PyTorch's gate order r, z, n; ``n = tanh(W_in x + b_in + r ⊙ (W_hn h +
b_hn))``, ``h' = (1 − z) ⊙ n + z ⊙ h``, tanh taken as 2σ(2x) − 1, which is faster on the CPU) with the
module's own parameters, so checkpoints are unchanged;
``tests/model/test_gru_scan.py`` checks outputs and gradients against ``nn.GRU``. Off the CPU the encoder
keeps ``nn.GRU`` (cuDNN's fused GRU on CUDA), which this scan does not beat.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable


def gru_last_state(x: Tensor, batch_sizes: list[int], gru: nn.GRU) -> Tensor:
    """Final hidden states ``(batch_sizes[0], H)`` of ``gru`` (one layer, unidirectional) started at zero.

    :param x: ``(sum(batch_sizes), input_size)`` inputs packed time-major: the rows of step ``t`` follow
        those of step ``t − 1``, and step ``t`` holds the first ``batch_sizes[t]`` sequences (sequences
        sorted by decreasing length).
    :param batch_sizes: running sequences per step, non-increasing, the first positive.
    """
    weights = (gru.weight_ih_l0, gru.bias_ih_l0, gru.weight_hh_l0, gru.bias_hh_l0)
    grad = torch.is_grad_enabled() and any(t.requires_grad for t in (x, *weights))
    if grad:
        return _GRUScan.apply(x, batch_sizes, *weights)
    with torch.no_grad():
        return _scan(x, batch_sizes, *weights)


def _scan(
    x: Tensor, batch_sizes: list[int], w_ih: Tensor, b_ih: Tensor, w_hh: Tensor, b_hh: Tensor
) -> Tensor:
    """The forward alone (inference): the state updated in place, nothing kept."""
    hidden, n = w_hh.shape[1], batch_sizes[0]
    h = x.new_zeros(n, hidden)
    gi, gh, scratch = (x.new_empty(n, 3 * hidden) for _ in range(3))
    start = 0
    for m in batch_sizes:
        prev = h[:m]
        torch.addmm(b_ih, x[start : start + m], w_ih.t(), out=gi[:m])
        torch.addmm(b_hh, prev, w_hh.t(), out=gh[:m])
        rz = torch.add(gi[:m, : 2 * hidden], gh[:m, : 2 * hidden], out=scratch[:m, : 2 * hidden]).sigmoid_()
        cand = scratch[:m, 2 * hidden :]
        _tanh_(torch.addcmul(gi[:m, 2 * hidden :], rz[:, :hidden], gh[:m, 2 * hidden :], out=cand))
        diff = torch.sub(prev, cand, out=gh[:m, :hidden])
        prev.copy_(torch.addcmul(cand, rz[:, hidden:], diff, out=gh[:m, hidden : 2 * hidden]))
        start += m
    return h


class _GRUScan(torch.autograd.Function):
    """Forward keeps each step's state and the gate derivatives, packed like ``x``; backward walks the
    steps back.

    Input projections are made per step (``m × input_size`` by ``input_size × 3H``), so no
    ``(rows × 3H)`` tensor of projections or of their gradients is ever allocated: on the CPU, writing
    fresh pages of that size cost more than the products themselves. The derivatives of the
    nonlinearities do not depend on the incoming gradient, so the forward writes them while the step's
    gates are in cache; the weight gradients are accumulated step by step.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, x: Tensor, batch_sizes: list[int], w_ih: Tensor, b_ih: Tensor, w_hh: Tensor, b_hh: Tensor
    ) -> Tensor:
        hidden, total, n = w_hh.shape[1], x.shape[0], batch_sizes[0]
        states = x.new_empty(total, hidden)  # h after each packed row's step
        rz = x.new_empty(total, 2 * hidden)  # reset and update gates
        d_gate = x.new_empty(total, 2 * hidden)  # ∂h'/∂(r, z pre-activations) per unit of ∂h'/∂(n, h')
        d_tanh = x.new_empty(total, hidden)  # 1 − n²
        gi, gh = x.new_empty(n, 3 * hidden), x.new_empty(n, 3 * hidden)
        cand = x.new_empty(n, hidden)  # the candidate state n
        one = x.new_ones(())
        prev, start = x.new_zeros(n, hidden), 0
        for m in batch_sizes:
            rows = slice(start, start + m)
            prev = prev[:m]
            torch.addmm(b_ih, x[rows], w_ih.t(), out=gi[:m])
            torch.addmm(b_hh, prev, w_hh.t(), out=gh[:m])
            r_z = torch.add(gi[:m, : 2 * hidden], gh[:m, : 2 * hidden], out=rz[rows]).sigmoid_()
            n_ = torch.addcmul(gi[:m, 2 * hidden :], r_z[:, :hidden], gh[:m, 2 * hidden :], out=cand[:m])
            _tanh_(n_)
            torch.addcmul(one, n_, n_, value=-1.0, out=d_tanh[rows])
            dg = torch.addcmul(r_z, r_z, r_z, value=-1.0, out=d_gate[rows])  # sigmoid' = s (1 − s)
            dg[:, :hidden].mul_(gh[:m, 2 * hidden :])  # r scales W_hn h + b_hn
            diff = torch.sub(prev, n_, out=gh[:m, :hidden])  # h' = n + z (h − n)
            dg[:, hidden:].mul_(diff)
            torch.addcmul(n_, r_z[:, hidden:], diff, out=states[rows])
            prev, start = states[rows], start + m
        ctx.save_for_backward(x, w_ih, w_hh, states, rz, d_gate, d_tanh)
        ctx.batch_sizes = batch_sizes
        return states.index_select(0, _last_rows(batch_sizes, x.device))

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad_h: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        x, w_ih, w_hh, states, rz, d_gate, d_tanh = ctx.saved_tensors
        sizes: list[int] = ctx.batch_sizes
        hidden, n = w_hh.shape[1], sizes[0]
        starts = _starts(sizes)
        d_x = torch.empty_like(x) if ctx.needs_input_grad[0] else None
        d_w_ih, d_b_ih = torch.zeros_like(w_ih), w_ih.new_zeros(3 * hidden)
        d_w_hh, d_b_hh = torch.zeros_like(w_hh), w_hh.new_zeros(3 * hidden)
        d_gi, d_gh = grad_h.new_empty(n, 3 * hidden), grad_h.new_empty(n, 3 * hidden)
        dh, gz = grad_h.new_zeros(grad_h.shape), grad_h.new_empty(grad_h.shape)
        for t in range(len(sizes) - 1, -1, -1):
            m, ending = sizes[t], sizes[t + 1] if t + 1 < len(sizes) else 0
            rows = slice(starts[t], starts[t] + m)
            dh[ending:m] = grad_h[ending:m]  # sequences whose last step is t start their gradient here
            g, r, z = dh[:m], rz[rows, :hidden], rz[rows, hidden:]
            torch.mul(g, z, out=gz[:m])
            d_n = torch.mul(g - gz[:m], d_tanh[rows], out=d_gi[:m, 2 * hidden :])  # h' = (1 − z) n + z h
            torch.mul(d_n, d_gate[rows, :hidden], out=d_gi[:m, :hidden])
            torch.mul(g, d_gate[rows, hidden:], out=d_gi[:m, hidden : 2 * hidden])
            d_gh[:m, : 2 * hidden] = d_gi[:m, : 2 * hidden]
            torch.mul(d_n, r, out=d_gh[:m, 2 * hidden :])
            if t:  # the state this step started from (zero at the first step: no weight gradient)
                d_w_hh.addmm_(d_gh[:m].t(), states[starts[t - 1] : starts[t - 1] + m])
            d_b_hh += d_gh[:m].sum(0)
            d_w_ih.addmm_(d_gi[:m].t(), x[rows])
            d_b_ih += d_gi[:m].sum(0)
            if d_x is not None:
                torch.mm(d_gi[:m], w_ih, out=d_x[rows])
            torch.addmm(gz[:m], d_gh[:m], w_hh, out=dh[:m])
        return d_x, None, d_w_ih, d_b_ih, d_w_hh, d_b_hh


def _tanh_(x: Tensor) -> Tensor:
    """``tanh`` in place, as ``2 σ(2x) − 1``: on the CPU torch's ``tanh_`` takes 2.5× as long as these four
    kernels (293 against 118 µs on a lane-node step's 2,852 × 32 states, 1 thread), within 2e-7 of it."""
    return x.mul_(2.0).sigmoid_().mul_(2.0).sub_(1.0)


def _starts(batch_sizes: list[int]) -> list[int]:
    """First packed row of each step."""
    return [sum(batch_sizes[:t]) for t in range(len(batch_sizes))]


def _last_rows(batch_sizes: list[int], device: torch.device) -> Tensor:
    """``(batch_sizes[0],)`` the packed row of each sequence's last step (sequence i runs while
    ``batch_sizes[t] > i``)."""
    sizes = torch.tensor(batch_sizes)
    lengths = (sizes[None, :] > torch.arange(batch_sizes[0])[:, None]).sum(1)
    starts = torch.tensor(_starts(batch_sizes))
    return (starts[lengths - 1] + torch.arange(batch_sizes[0])).to(device)
