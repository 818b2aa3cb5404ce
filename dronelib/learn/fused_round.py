"""One gradient round of a stack of MLP Q-networks (``dronelib.learn.stacked``) as one call:
the online forward, each run's weighted Huber loss and the gradients, with no Python or
autograd engine between the ops.

``loss_and_grads`` is the reference: autograd's backward of ``stacked_forward`` + gather +
``huber_loss`` + the per-run means. ``fused_loss_and_grads`` is the same computation in
``fused_round.cpp``, a C++ extension torch compiles on first use (``torch.utils.cpp_extension``:
a C++ compiler and ninja; about 20 s, once per torch version, under ``build/torch_extensions``
or ``$TORCH_EXTENSIONS_DIR/torch_extensions``). It calls the same ATen ops autograd's
backward does, in the same order and layouts, so its losses and gradients are the reference's
bit for bit
(``tests/test_fused_round.py``); what it saves is the ~5-10 us of Python and dispatch around
each of a round's ~30 ops and the autograd graph (figures in ``docs/performance.md``).

The extension also runs ``replay.LockstepIntegers``' draws (``fused_lemire_draw``, its
``kernel``). ``kernels()`` says which the stack uses: ``FUSED`` where the extension builds,
else ``REFERENCE`` (numpy and autograd) with one warning that names the reason (the results
are the same either way, only slower). ``DRONELIB_FUSED_ROUND=0`` turns the extension off.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import sys
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

SOURCE = Path(__file__).with_name("fused_round.cpp")
EXTENSION = "dronelib_fused_round"
ENV_SWITCH = "DRONELIB_FUSED_ROUND"
"""Set to 0 to train stacks with the reference (autograd) round instead of the extension."""


def loss_and_grads(
    params: Sequence[torch.Tensor],
    transposed: Sequence[bool],
    obs: torch.Tensor,
    action: torch.Tensor,
    y: torch.Tensor,
    weights: torch.Tensor,
    delta: float,
    spans: Sequence[int],
) -> list[torch.Tensor]:
    """``[*grads, loss, q, bound]`` of one round, by autograd.

    ``params`` are a stack's ``[W0, b0, W1, b1, ...]`` (``stacked.stack_networks``; weight i
    kept as W^T where ``transposed[i]``), ``obs`` (G, B, obs_dim), ``action`` (G, B) int64,
    ``y`` the TD targets and ``weights`` the per-sample weights, both (G, B). ``spans`` lists
    (start, stop, size) triples, flat: rows [start, stop) are runs whose loss is the mean of
    their first ``size`` weighted Huber losses (the rest is padding). Returns each parameter's
    gradient of the sum of the runs' losses, in its layout, then the losses (G,) and the
    Q-values of the actions taken, q (G, B), detached, and the L2 norm of all the gradients
    together (a 0-d tensor: a bound on each run's own gradient norm)."""
    leaves = [p.detach().requires_grad_() for p in params]
    x = obs
    n_layers = len(leaves) // 2
    for i in range(n_layers):
        weight, bias = leaves[2 * i], leaves[2 * i + 1]
        x = torch.baddbmm(bias.unsqueeze(1), x, weight if transposed[2 * i] else weight.mT)
        if i < n_layers - 1:
            x = torch.relu(x)
    q = x.gather(2, action.unsqueeze(2))[..., 0]
    weighted = weights * F.huber_loss(q, y, reduction="none", delta=delta)
    triples = [tuple(spans[k : k + 3]) for k in range(0, len(spans), 3)]
    if len(triples) == 1 and triples[0][2] == weighted.shape[1]:
        loss = weighted.mean(dim=1)
    else:
        loss = torch.cat([weighted[a:z, :size].mean(dim=1) for a, z, size in triples])
    # d total / d loss_r = 1: each run gets its own loss's gradient.
    grads = torch.autograd.grad(loss.sum(), leaves)
    with torch.no_grad():  # clip_grad_norm_'s norm of all the gradients together
        bound = torch.nn.utils.get_total_norm(grads, foreach=True)
    return [*grads, loss.detach(), q.detach(), bound]


@functools.cache
def _extension():
    """The compiled extension module (cached per process); raises what the build raises."""
    from torch.utils import cpp_extension

    root = os.environ.get("TORCH_EXTENSIONS_DIR") or Path(__file__).parents[2] / "build"
    build_dir = Path(root) / "torch_extensions" / f"torch-{torch.__version__}" / "fused_round"
    build_dir.mkdir(parents=True, exist_ok=True)
    if not (build_dir / f"{EXTENSION}.so").exists():
        note = f"dronelib: compiling {SOURCE.name} into {build_dir} (once, about 20 s)"
        print(note, file=sys.stderr)
    path = os.environ.get("PATH", "")
    try:  # torch runs ninja from PATH: the venv's (the ninja package) when none is there
        import ninja

        os.environ["PATH"] = os.pathsep.join([path, ninja.BIN_DIR])
    except ImportError:
        pass
    try:
        return cpp_extension.load(
            name=EXTENSION,
            sources=[str(SOURCE)],
            build_directory=str(build_dir),
            extra_cflags=["-O2"],
            verbose=False,
        )
    finally:
        os.environ["PATH"] = path


def fused_loss_and_grads(
    params, transposed, obs, action, y, weights, delta, spans
) -> list[torch.Tensor]:
    """``loss_and_grads`` in the C++ extension (the same arguments, the same bits)."""
    return _extension().loss_and_grads(
        list(params), list(transposed), obs, action, y, weights, float(delta), list(spans)
    )


def fused_lemire_draw(words, start, end, rows, sizes, bounds):
    """A ``replay.LockstepIntegers`` kernel in the extension (its ``kernel`` says what it
    returns); ``words`` uint64, ``start`` and ``end`` int64 arrays, the others sequences of
    ints."""
    result = _extension().lemire_draw(
        torch.from_numpy(words.view(np.int64)),
        torch.from_numpy(start),
        torch.from_numpy(end),
        rows,
        sizes,
        bounds,
    )
    if len(result) == 1:
        return None
    return result[0].numpy(), result[1].numpy()


@dataclasses.dataclass(frozen=True)
class RoundKernels:
    """The computations of a stack's gradient round that the extension can run."""

    loss_and_grads: Callable[..., list[torch.Tensor]]
    """``loss_and_grads``'s signature and results."""
    lemire_draw: Callable | None
    """A ``LockstepIntegers`` kernel, or None for its own numpy arithmetic."""


REFERENCE = RoundKernels(loss_and_grads, None)
FUSED = RoundKernels(fused_loss_and_grads, fused_lemire_draw)


@functools.cache
def kernels() -> RoundKernels:
    """``FUSED`` if the extension builds and is not switched off (``ENV_SWITCH``), else
    ``REFERENCE`` (with a warning that says why). Cached per process."""
    if os.environ.get(ENV_SWITCH, "1") == "0":
        return REFERENCE
    try:
        _extension()
    except Exception as error:  # no compiler, no ninja, a read-only build folder, ...
        warnings.warn(
            f"dronelib: the fused gradient round did not build ({type(error).__name__}: "
            f"{str(error).strip()[:300]}); stacks train with the autograd round instead "
            f"(the same results, slower). Set {ENV_SWITCH}=0 to skip the build.",
            RuntimeWarning,
            stacklevel=2,
        )
        return REFERENCE
    return FUSED
