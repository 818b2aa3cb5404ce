"""The fused gradient round (``dronelib.learn.fused_round``): the C++ extension gives the
autograd reference's losses, Q-values, gradients (values and layouts) and norm bit for bit."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from dronelib.learn import fused_round
from dronelib.learn.dqn import QNetwork
from dronelib.learn.replay import LockstepIntegers
from dronelib.learn.stacked import stack_networks


def _round_inputs(G, B, obs_dim, hidden, n_actions, sizes, transposed, seed):
    torch.manual_seed(seed)
    nets = [QNetwork(obs_dim, n_actions, hidden) for _ in range(G)]
    params = stack_networks(nets, transposed)
    flags = [i in transposed for i in range(len(params))]
    # One-hot blocks like the rendezvous's observations, and dense ones.
    obs = torch.rand(G, B, obs_dim)
    obs[: G // 2] = (obs[: G // 2] < 0.1).float()
    action = torch.randint(0, n_actions, (G, B))
    y = 3 * torch.randn(G, B)  # both sides of the Huber kink
    sizes_t = torch.tensor(sizes)
    weights = (torch.arange(B) < sizes_t[:, None]).float() * torch.rand(G, 1).add(0.5)
    spans, start = [], 0
    for size in dict.fromkeys(sizes):  # sizes sorted: each size one run of rows
        stop = start + sizes.count(size)
        spans += [start, stop, size]
        start = stop
    return params, flags, obs, action, y, weights, spans


CASES = [
    # G, B, obs_dim, hidden, n_actions, sizes, transposed weights
    (1, 32, 50, (64, 64), 25, [32], {0, 2}),
    (18, 32, 50, (64, 64), 25, [16] * 9 + [32] * 9, {0, 2}),
    (36, 32, 50, (16, 16), 25, [16] * 18 + [32] * 18, {0, 2}),
    (5, 24, 10, (32,), 5, [8, 8, 24, 24, 24], set()),
    (3, 16, 7, (12, 20, 8), 4, [16, 16, 16], {2}),
    (4, 64, 4, (64, 64), 6, [64] * 4, {0, 2, 4}),
]


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("delta", [1.0, 0.25])
def test_the_extension_gives_the_autograd_round_bit_for_bit(case, delta):
    G, B, obs_dim, hidden, n_actions, sizes, transposed = case
    args = _round_inputs(G, B, obs_dim, hidden, n_actions, sizes, transposed, seed=G + B)
    expected = fused_round.loss_and_grads(*args[:6], delta, args[6])
    got = fused_round.fused_loss_and_grads(*args[:6], delta, args[6])
    assert len(got) == len(expected) == len(args[0]) + 3
    for i, (a, b) in enumerate(zip(got, expected, strict=True)):
        assert a.shape == b.shape and a.stride() == b.stride(), f"output {i}"
        assert torch.equal(a, b), f"output {i} differs by {(a - b).abs().max().item()}"


def test_padding_columns_get_no_gradient():
    # A run of batch 8 padded to 16: what its padded columns hold changes nothing.
    args = list(_round_inputs(2, 16, 6, (8,), 3, [8, 16], set(), seed=1))
    first = fused_round.fused_loss_and_grads(*args[:6], 1.0, args[6])
    args[2] = args[2].clone()
    args[2][0, 8:] = 5.0
    args[4] = args[4].clone()
    args[4][0, 8:] = -7.0
    second = fused_round.fused_loss_and_grads(*args[:6], 1.0, args[6])
    for a, b in zip(first[:-2], second[:-2], strict=True):  # q differs on the padding
        assert torch.equal(a, b)


def test_the_stack_uses_the_extension_unless_switched_off(monkeypatch):
    fused_round.kernels.cache_clear()
    try:
        assert fused_round.kernels() is fused_round.FUSED
        monkeypatch.setenv(fused_round.ENV_SWITCH, "0")
        fused_round.kernels.cache_clear()
        assert fused_round.kernels() is fused_round.REFERENCE
    finally:
        fused_round.kernels.cache_clear()


def test_a_failed_build_falls_back_to_autograd_with_a_warning(tmp_path):
    # A fresh process whose build folder cannot be written: the stack still trains.
    blocked = tmp_path / "blocked"
    blocked.write_text("a file where the build folder should go")
    code = (
        "import warnings; from dronelib.learn import fused_round as f\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always'); fn = f.kernels()\n"
        "assert fn is f.REFERENCE, fn\n"
        "assert any('did not build' in str(x.message) for x in w), [str(x.message) for x in w]\n"
    )
    env = dict(os.environ, TORCH_EXTENSIONS_DIR=str(blocked))
    env.pop(fused_round.ENV_SWITCH, None)
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_the_extensions_draws_are_numpys():
    def generators():
        return [np.random.default_rng(seed) for seed in range(6)]

    own, lockstep = generators(), LockstepIntegers(generators(), fused_round.fused_lemire_draw)
    rng = np.random.default_rng(99)
    for _ in range(300):  # past several refills of every generator's words
        rows = np.sort(rng.choice(6, size=rng.integers(1, 7), replace=False))
        sizes = rng.integers(1, 40, size=len(rows))
        bounds = rng.choice([1, 2, 7, 128, 4096, 2**31 + 11, 2**32 - 1], size=len(rows))
        got = lockstep.draw(rows, sizes, bounds)
        for g, (r, size, n) in enumerate(zip(rows, sizes, bounds, strict=True)):
            expected = own[r].integers(0, n, size=size, dtype=np.int64)
            np.testing.assert_array_equal(got[g, :size], expected)
            assert not got[g, size:].any()


def test_the_extensions_draws_refuse_bad_bounds_and_sizes():
    lockstep = LockstepIntegers([np.random.default_rng(0)], fused_round.fused_lemire_draw)
    for sizes, bounds in (([4], [0]), ([4], [2**32]), ([0], [5])):
        with pytest.raises(ValueError, match="bounds must be in"):
            lockstep.draw([0], sizes, bounds)
