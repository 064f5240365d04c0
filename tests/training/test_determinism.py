"""The same seed gives the same bits alone, beside other jobs, and with any ``--jobs``.

Two causes were found (``predzoo/seeding.py``, ``predzoo/leaderboard/runner.py``):

- under load: the backward of ``h[idx]`` is ``index_put_(accumulate=True)``, which with two threads adds
  into the gradient with atomic float adds in whatever order the threads are scheduled. The trainer
  runs with torch's deterministic CPU kernels, which take the serial loop.
- ``--jobs``: each worker used ``cpu_count // jobs`` threads, and the thread count changes how gemm and
  reductions split their sums. Workers now use ``--cpus-per-run`` threads whatever ``--jobs`` is.
"""

from __future__ import annotations

import threading

import pytest
import torch

from predzoo.leaderboard.plan import DataSpec, Plan
from predzoo.leaderboard.runner import Runner
from predzoo.run_config import RunConfig
from predzoo.seeding import deterministic_kernels, on_deterministic_kernels
from predzoo.training import trainer


@pytest.fixture
def two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def _index_backward(idx: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """The gradient of ``x[idx]``: what the encoder's and decoders' gathers run in every backward pass."""
    x = torch.zeros(32, grad.shape[1], requires_grad=True)
    x[idx].backward(grad)
    assert x.grad is not None
    return x.grad


def _busy(stop: threading.Event) -> None:
    """Load on the cores (the GIL is released inside torch ops), so the two threads interleave."""
    a = torch.randn(256, 256)
    while not stop.is_set():
        a @ a


def test_the_backward_of_indexing_is_bitwise_reproducible_under_load(two_threads):
    g = torch.Generator().manual_seed(0)
    # a batch's worth of gathers: 14,908 rows (the size that differed in a real run) onto 32 targets
    idx = torch.randint(0, 32, (14_908,), generator=g)
    grad = torch.randn(14_908, 32, generator=g)
    stop = threading.Event()
    load = threading.Thread(target=_busy, args=(stop,), daemon=True)
    load.start()
    try:
        with deterministic_kernels("cpu"):
            ref = _index_backward(idx, grad)
            same = [torch.equal(_index_backward(idx, grad), ref) for _ in range(30)]
    finally:
        stop.set()
        load.join()
    assert all(same), f"{same.count(False)} of 30 gradients differ from the first"
    # and it is the sum the serial loop gives, in index order
    expected = torch.zeros(32, 32, dtype=torch.float64).index_add_(0, idx, grad.double())
    assert torch.allclose(ref.double(), expected, atol=1e-4)


def test_train_itself_runs_on_deterministic_kernels(fixture_caches, tmp_path, monkeypatch):
    """Seen from inside a real ``train`` call (where it builds its loaders), not from the decorator alone."""
    seen = []

    class Stop(Exception):
        pass

    def spy(*args, **kwargs):
        seen.append(torch.are_deterministic_algorithms_enabled())
        raise Stop

    before = torch.are_deterministic_algorithms_enabled()
    monkeypatch.setattr(trainer, "make_loader", spy)
    run = RunConfig(
        encoder="gat2", decoder="pgp", pretrain_epochs=1, finetune_epochs=1, train_limit=8, val_limit=8
    )
    with pytest.raises(Stop):
        trainer.train(run, *fixture_caches, tmp_path / "run")
    assert seen == [True] and torch.are_deterministic_algorithms_enabled() == before


def test_the_deterministic_kernels_decorator_restores_the_setting():
    seen = {}

    def fake(*args, **kwargs):
        seen["inside"] = torch.are_deterministic_algorithms_enabled()
        # without the NaN fill of new tensors, which deterministic mode adds by default
        seen["fill"] = torch.utils.deterministic.fill_uninitialized_memory
        return "done"

    before = torch.are_deterministic_algorithms_enabled()
    fill_before = torch.utils.deterministic.fill_uninitialized_memory
    torch.utils.deterministic.fill_uninitialized_memory = True  # torch's default
    try:
        assert on_deterministic_kernels(fake)(None, "a", "b", "c") == "done"
        assert seen == {"inside": True, "fill": False}
        assert torch.are_deterministic_algorithms_enabled() == before
        assert torch.utils.deterministic.fill_uninitialized_memory is True
    finally:
        torch.utils.deterministic.fill_uninitialized_memory = fill_before
    with deterministic_kernels("cuda"):  # CUDA keeps its own (faster) kernels
        assert torch.are_deterministic_algorithms_enabled() == before


def test_worker_threads_do_not_depend_on_jobs_or_the_environment(monkeypatch, tmp_path):
    plan = Plan((), (), DataSpec("d", "v", "a", "b", "c"), "tiny", (0,), {}, "")
    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    counts = {
        (jobs, cpus): Runner(plan, tmp_path, {}, jobs=jobs, cpus_per_run=cpus)._threads()
        for jobs in (1, 2, 4)
        for cpus in (1, 2)
    }
    assert counts == {(jobs, cpus): cpus for jobs, cpus in counts}


@pytest.mark.parametrize("decoder", ["pgp", "goals_lv", "lv_only", "mtp"])
def test_no_tensor_is_read_before_it_is_written(decoder):
    """Deterministic kernels run without torch's NaN fill of new tensors; with the fill on, a training
    step (GRU scans, decoder, loss, backward) must give the same bits, so no buffer is read unwritten."""
    from predzoo.data.batch import collate
    from predzoo.registry import build_predictor
    from predzoo.testing import random_batch_samples

    batch = collate([*random_batch_samples(0, 2), *random_batch_samples(1, 1, num_agents=3, depth=2)])

    def step(fill: bool) -> list[torch.Tensor]:
        torch.manual_seed(0)
        samples = {} if decoder == "mtp" else {"train_samples": 40, "eval_samples": 40}
        model = build_predictor("gat2", decoder, **samples).train()
        with deterministic_kernels("cpu"):
            torch.utils.deterministic.fill_uninitialized_memory = fill
            loss = model.loss(batch, model(batch, generator=torch.Generator().manual_seed(1)))["total"]
            loss.backward()
            with torch.no_grad():
                traj = model.predict(batch, generator=torch.Generator().manual_seed(2)).traj
        return [loss.detach(), traj, *(p.grad for p in model.parameters() if p.grad is not None)]

    filled, plain = step(fill=True), step(fill=False)
    assert all(torch.isfinite(t).all() for t in filled)
    assert all(torch.equal(a, b) for a, b in zip(filled, plain, strict=True))


@pytest.mark.parametrize(
    ("optimizer", "default"),
    [
        ("adam", lambda params: torch.optim.Adam(params, lr=1e-3)),
        ("adamw_step", lambda params: torch.optim.AdamW(params, lr=1e-3, weight_decay=1e-2)),
    ],
)
def test_the_trainers_optimiser_steps_as_torchs_default_does(optimizer, default):
    """Finished leaderboard runs are reused by config digest, so the optimiser's implementation must not
    change their bits: predzoo's ``foreach`` Adam / AdamW against torch's default loop over
    the parameters."""
    from predzoo.data.batch import collate
    from predzoo.registry import build_predictor
    from predzoo.run_config import RunConfig
    from predzoo.testing import random_batch_samples

    batch = collate(random_batch_samples(0, 3))
    config = RunConfig(encoder="gat2", decoder="pgp", lr=1e-3, optimizer=optimizer)
    params = []
    for make in (lambda model: default(model.parameters()), lambda model: trainer._optimizer(config, model)):
        torch.manual_seed(0)
        model = build_predictor("gat2", "pgp", train_samples=40, eval_samples=40).train()
        opt = make(model)
        with deterministic_kernels("cpu"):
            for step in range(3):
                loss = model.loss(batch, model(batch, generator=torch.Generator().manual_seed(step)))["total"]
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
        params.append([p.detach() for p in model.parameters()])
    assert all(torch.equal(a, b) for a, b in zip(*params, strict=True))
