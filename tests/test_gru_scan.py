"""The packed GRU scan (``predzoo.model.gru``, issue 10), eager and compiled, against ``nn.GRU``.

``SequenceEncoder.padded`` runs ``nn.GRU`` over each sequence's valid steps moved to the front (what the
encoder did before the scan, and what it still does on CUDA); ``SequenceEncoder.packed`` steps only the
running rows and back-propagates by hand. Both must give the same encodings (1e-5) and the same gradients
for every parameter and the input (1e-4), with and without autograd, on random masks, on the fixture
dataroot's batches, and on the edge cases: all steps valid, a single step, no valid step at all, and a
batch where every sequence has the same length. Every such test runs twice: with the eager scan and with
the compiled one (``predzoo.model.gru_kernel``; skipped only where no C++ compiler is installed).
"""

from __future__ import annotations

import os
import shutil
import sys
import time
import warnings
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import torch

from predzoo.data.batch import collate
from predzoo.model import gru_kernel
from predzoo.model.encoder import SequenceEncoder
from predzoo.model.gru import _GRUScan, gru_last_state
from predzoo.testing import random_batch_samples

TOL_OUT = {"atol": 1e-5, "rtol": 1e-5}
TOL_GRAD = {"atol": 1e-4, "rtol": 1e-4}
HAS_COMPILER = shutil.which(os.environ.get("CXX", "c++")) is not None  # what torch builds with


@pytest.fixture(params=["eager", "compiled"])
def scan(request, monkeypatch):
    """A test that takes it runs once per scan; where a compiler is installed the compiled scan must build."""
    if request.param == "compiled" and not HAS_COMPILER:
        pytest.skip("no C++ compiler: the compiled scan cannot be built here")
    monkeypatch.setenv(gru_kernel.ENV, request.param)
    return request.param


@pytest.fixture
def compiled(monkeypatch):
    """For the tests about the compiled scan alone."""
    if not HAS_COMPILER:
        pytest.skip("no C++ compiler: the compiled scan cannot be built here")
    monkeypatch.setenv(gru_kernel.ENV, "compiled")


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
def test_random_masks(seed, scan):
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
def test_edge_masks(mask, scan):
    torch.manual_seed(0)
    enc = SequenceEncoder(3, 4, 5)
    assert_equivalent(enc, torch.randn(*mask.shape, 3), mask)


def test_no_valid_step_gives_zeros_that_no_weight_takes_part_in(scan):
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


def test_gradients_reach_the_weights_when_the_input_needs_none(scan):
    torch.manual_seed(1)
    enc = SequenceEncoder(3, 4, 5)
    x, mask = torch.randn(7, 6, 3), torch.rand(7, 6) < 0.7
    enc.packed(x, mask).sum().backward()
    fast = [p.grad.clone() for p in enc.parameters()]
    enc.zero_grad()
    enc.padded(x, mask).sum().backward()
    for a, b in zip(fast, [p.grad for p in enc.parameters()], strict=True):
        torch.testing.assert_close(a, b, **TOL_GRAD)


def test_fixture_batch_sequences(scan):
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


def test_packed_layout_matches_pack_padded_sequence(scan):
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


def test_the_compiled_scan_agrees_with_the_eager_one_at_lane_node_size(compiled):
    """Lane-node sized: 600 sequences of 1 to 17 steps, input 16, hidden 32, outputs and every gradient."""
    g = torch.Generator().manual_seed(5)
    torch.manual_seed(5)
    gru = torch.nn.GRU(16, 32)
    lengths = torch.randint(1, 18, (600,), generator=g).sort(descending=True).values
    sizes = [int((lengths > t).sum()) for t in range(int(lengths[0]))]
    x = torch.randn(sum(sizes), 16, generator=g)
    weight = torch.randn(600, 32, generator=g)
    found = []
    threads = torch.get_num_threads()
    torch.set_num_threads(2)  # the rows split into chunks, as on the 2-core machine
    try:
        for kind in ("eager", "compiled"):
            gru.zero_grad(set_to_none=True)
            xi = x.clone().requires_grad_()
            with pytest.MonkeyPatch.context() as mp:
                mp.setenv(gru_kernel.ENV, kind)
                out = gru_last_state(xi, sizes, gru)
                (out * weight).sum().backward()
                with torch.no_grad():
                    inferred = gru_last_state(x, sizes, gru)
            found.append([out.detach(), inferred, xi.grad, *(p.grad for p in gru.parameters())])
    finally:
        torch.set_num_threads(threads)
    (eager_out, eager_inferred, *eager_grads), (out, inferred, *grads) = found
    torch.testing.assert_close(out, eager_out, **TOL_OUT)
    torch.testing.assert_close(inferred, eager_inferred, **TOL_OUT)
    for a, b in zip(grads, eager_grads, strict=True):
        torch.testing.assert_close(a, b, **TOL_GRAD)


def test_loading_the_compiled_scan_leaves_denormals_alone(compiled):
    """GCC < 13 links a shared library built with -ffast-math so that loading it turns on flush-to-zero
    for the whole process: torch's and numpy's arithmetic must keep their denormals."""
    assert gru_kernel.compiled_scan() is not None
    tiny = 1e-39  # below float32's smallest normal, 1.2e-38
    assert np.float32(tiny) * np.float32(1.0) != 0.0
    assert (torch.tensor([tiny]) * 1.0).item() != 0.0


def test_a_failed_build_falls_back_to_the_eager_scan_with_one_warning(monkeypatch, compiled):
    monkeypatch.setenv(gru_kernel.ENV, "auto")
    monkeypatch.setattr(gru_kernel, "_built", lambda retry=False: (None, "CalledProcessError: no compiler"))
    gru_kernel._warn_once.cache_clear()
    torch.manual_seed(0)
    gru = torch.nn.GRU(3, 4)
    x = torch.randn(9, 3)
    with pytest.warns(RuntimeWarning, match="eager scan runs instead"):
        out = gru_last_state(x, [4, 3, 2], gru)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per process, not once per call
        again = gru_last_state(x, [4, 3, 2], gru)
    expected = _GRUScan.apply(
        x, [4, 3, 2], gru.weight_ih_l0, gru.bias_ih_l0, gru.weight_hh_l0, gru.bias_hh_l0
    )
    assert torch.equal(out, expected) and torch.equal(again, expected)
    monkeypatch.setenv(gru_kernel.ENV, "compiled")  # asked for by name: an error, not a fallback
    with pytest.raises(RuntimeError, match="could not be built: CalledProcessError: no compiler"):
        gru_last_state(x, [4, 3, 2], gru)
    gru_kernel._warn_once.cache_clear()


def test_an_unknown_scan_choice_is_refused_by_name(monkeypatch):
    monkeypatch.setenv(gru_kernel.ENV, "fast")
    with pytest.raises(ValueError, match=r"PREDZOO_GRU_SCAN='fast': expected one of auto, compiled, eager$"):
        gru_last_state(torch.randn(3, 3), [2, 1], torch.nn.GRU(3, 4))


def test_the_build_is_named_for_its_python_torch_and_source(monkeypatch, tmp_path):
    """A shared extension cache must never hand one machine another's build, or a stale one."""
    name, _, _ = gru_kernel.build_flags()
    assert name.isidentifier()  # torch makes it the C++ module's name
    assert torch.__version__.split("+")[0].replace(".", "_") in name
    assert sys.implementation.cache_tag.replace("-", "_") in name
    edited = tmp_path / "gru_scan.cpp"
    edited.write_bytes(gru_kernel.SOURCE.read_bytes() + b"// edited\n")
    monkeypatch.setattr(gru_kernel, "SOURCE", edited)
    assert gru_kernel.build_flags()[0] != name


def test_the_training_and_inference_passes_of_the_compiled_scan_give_the_same_bits(compiled):
    """Predictions without autograd must be the bits of the autograd pass (test_model_decoders)."""
    from predzoo.model.gru import _last_rows

    kernel = gru_kernel.compiled_scan()
    g = torch.Generator().manual_seed(2)
    gru = torch.nn.GRU(16, 32)
    weights = [p.detach() for p in (gru.weight_ih_l0, gru.bias_ih_l0, gru.weight_hh_l0, gru.bias_hh_l0)]
    lengths = torch.randint(1, 18, (700,), generator=g).sort(descending=True).values
    sizes = [int((lengths > t).sum()) for t in range(int(lengths[0]))]
    x = torch.randn(sum(sizes), 16, generator=g)
    states = kernel.scan_forward(x, sizes, *weights, True)[0]
    assert torch.equal(
        states.index_select(0, _last_rows(sizes, x.device)), kernel.scan_forward(x, sizes, *weights, False)[0]
    )


@pytest.fixture
def fresh_build(monkeypatch, tmp_path):
    """An empty extension cache and no build tried yet in this process; the real one is restored after."""
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path / "extensions"))
    gru_kernel._built.cache_clear()
    gru_kernel._warn_once.cache_clear()
    yield tmp_path / "extensions"
    gru_kernel._built.cache_clear()
    gru_kernel._warn_once.cache_clear()


#: the shape of torch's report when a build fails: ninja's last line says nothing, the compiler's does
TORCH_REPORT = """Error building extension 'predzoo_gru_scan_x': [1/2] c++ -MMD -MF gru_scan.o.d -O3 -c gru_scan.cpp
FAILED: gru_scan.o
gru_scan.cpp:8:10: fatal error: torch/extension.h: No such file or directory
compilation terminated.
ninja: build stopped: subcommand failed."""


def _build_folder() -> Path:
    return gru_kernel.build_folder(gru_kernel.build_flags()[0])


def test_a_failed_build_leaves_a_note_that_spares_later_processes(monkeypatch, fresh_build):
    import torch.utils.cpp_extension as cpp

    tries = []

    def failing_load(*args, **kwargs):
        tries.append(args[0])
        raise RuntimeError(TORCH_REPORT)

    def later_process() -> ModuleType | None:
        gru_kernel._built.cache_clear()
        gru_kernel._warn_once.cache_clear()
        return gru_kernel.compiled_scan()

    monkeypatch.setattr(cpp, "load", failing_load)
    monkeypatch.setenv(gru_kernel.ENV, "auto")
    with pytest.warns(RuntimeWarning, match=r"fatal error: torch/extension[.]h: No such file") as caught:
        assert gru_kernel.compiled_scan() is None
    assert "build stopped" not in str(caught[0].message)
    assert len(tries) == 1
    with pytest.warns(
        RuntimeWarning,
        match=r"fatal error: torch/extension[.]h: No such file or directory [(]an earlier build",
    ):
        assert later_process() is None
    assert len(tries) == 1  # the note kept it from building again
    note = _build_folder() / gru_kernel.FAILED_NOTE
    assert "No such file" in note.read_text() and "build stopped" in note.read_text()  # torch's whole report

    toolchain = gru_kernel._toolchain()
    monkeypatch.setattr(gru_kernel, "_toolchain", lambda: toolchain + " (a compiler installed since)")
    with pytest.warns(RuntimeWarning, match="fatal error"):
        assert later_process() is None
    assert len(tries) == 2  # another toolchain: tried again (and noted again, for it)

    old = time.time() - gru_kernel.NOTE_TTL_S - 1
    os.utime(note, (old, old))
    with pytest.warns(RuntimeWarning, match="fatal error"):
        assert later_process() is None
    assert len(tries) == 3  # a day-old failure may have passed: tried again

    monkeypatch.setenv(gru_kernel.ENV, "compiled")  # asked for by name: it tries again at once
    with pytest.raises(RuntimeError, match=r"fatal error: torch/extension[.]h"):
        later_process()
    assert len(tries) == 4


def test_an_existing_build_is_loaded_whatever_a_note_says(monkeypatch, fresh_build):
    import torch.utils.cpp_extension as cpp

    loaded = ModuleType("built")
    monkeypatch.setattr(cpp, "load", lambda *args, **kwargs: loaded)
    monkeypatch.setenv(gru_kernel.ENV, "auto")
    folder = _build_folder()
    (folder / f"{gru_kernel.build_flags()[0]}.so").write_bytes(
        b""
    )  # built by a process that raced the failed one
    note = folder / gru_kernel.FAILED_NOTE
    note.write_text(f"{gru_kernel._toolchain()}\nRuntimeError\n{TORCH_REPORT}\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert gru_kernel.compiled_scan() is loaded
    assert not note.exists()


def test_builds_take_turns_and_a_dead_builder_s_lock_is_removed(fresh_build, capsys):
    fcntl = pytest.importorskip("fcntl")
    folder = fresh_build / "build"
    folder.mkdir(parents=True)
    (folder / "lock").write_text("")  # torch's, left by a builder killed mid-build: torch would wait forever
    with gru_kernel._exclusive(folder):
        assert not (folder / "lock").exists()
        with open(folder / gru_kernel.GUARD, "a") as other, pytest.raises(BlockingIOError):
            fcntl.flock(other.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)  # another process would wait here
    assert "removed the lock of a build that died" in capsys.readouterr().err
    with open(folder / gru_kernel.GUARD, "a") as other:
        fcntl.flock(other.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)  # released on the way out


def test_the_compiled_scan_refuses_a_layout_it_would_misread(compiled):
    kernel = gru_kernel.compiled_scan()
    gru = torch.nn.GRU(3, 4)
    weights = [p.detach() for p in (gru.weight_ih_l0, gru.bias_ih_l0, gru.weight_hh_l0, gru.bias_hh_l0)]
    for sizes, rows in (([3, 2, 3], 8), ([3, 2], 6), ([], 0)):
        with pytest.raises(RuntimeError, match="GRU scan"):
            kernel.scan_forward(torch.randn(rows, 3), sizes, *weights, False)


def test_the_cli_refuses_an_unknown_scan_setting_before_any_work(monkeypatch, capsys, tmp_path):
    from predzoo.cli import main

    monkeypatch.setenv(gru_kernel.ENV, "compile")
    assert main(["data", "fixture", "--out", str(tmp_path / "fixture")]) == 1
    err = capsys.readouterr().err
    assert "PREDZOO_GRU_SCAN='compile'" in err and "did you mean 'compiled'?" in err
    assert not (tmp_path / "fixture").exists()
