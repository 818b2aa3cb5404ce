"""A vectorized float64 sum tree for proportional prioritized replay (STUDY.md, "PER").

In the style of Dopamine's numpy sum tree: the tree only stores priorities and answers
prefix-sum queries; the transitions live in :mod:`dronelib.learn.replay`. Every batch operation is a
numpy expression per tree level, so a call costs ``O(batch * log2(capacity))`` with no Python
loop per item.

Layout: a flat heap of ``2 * P`` nodes, ``P`` the next power of two at or above ``capacity``.
Node 1 is the root, node ``k`` has children ``2k`` and ``2k + 1``, leaf ``i`` is node ``P + i``.
Leaves ``capacity .. P - 1`` are padding: their priority is 0 for ever, so they are never found.
"""

from __future__ import annotations

import numpy as np

from dronelib.common.checks import check_indices


class SumTree:
    """Priorities of ``capacity`` slots with O(log n) batched updates and prefix-sum search.

    Each internal node holds the float64 sum (and, in a parallel heap, the max) of its two
    children, always recomputed from them rather than patched by a delta, so no rounding error
    accumulates however many updates are made.
    """

    def __init__(self, capacity: int):
        if isinstance(capacity, bool) or not isinstance(capacity, int | np.integer):
            raise ValueError(f"capacity must be an int >= 1, got {capacity!r}")
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self._capacity = int(capacity)
        self._depth = (self._capacity - 1).bit_length()
        self._n_leaves = 1 << self._depth
        self._sum = np.zeros(2 * self._n_leaves, dtype=np.float64)
        self._max = np.zeros(2 * self._n_leaves, dtype=np.float64)

    @property
    def capacity(self) -> int:
        """Number of usable leaves."""
        return self._capacity

    @property
    def total(self) -> float:
        """Sum of all priorities (float64)."""
        return float(self._sum[1])

    @property
    def max_priority(self) -> float:
        """Largest priority currently stored (0.0 for an empty tree)."""
        return float(self._max[1])

    def get(self, indices) -> np.ndarray:
        """Float64 priorities of leaves ``indices`` (same shape as ``indices``)."""
        shape = np.shape(indices)
        flat = check_indices(indices, self._capacity)
        return self._sum[self._n_leaves + flat].reshape(shape)

    def set(self, indices, priorities) -> None:
        """Set leaves ``indices`` to ``priorities`` (broadcast to ``indices``).

        With repeated indices the last write wins, as a sequence of single writes would.
        """
        idx = check_indices(indices, self._capacity)
        pri = np.asarray(priorities, dtype=np.float64)
        try:
            pri = np.broadcast_to(pri, np.shape(indices)).ravel()
        except ValueError:
            raise ValueError(
                f"priorities of shape {pri.shape} do not match indices of shape {np.shape(indices)}"
            ) from None
        if idx.size == 0:
            return
        if not np.all(np.isfinite(pri)) or np.any(pri < 0):
            raise ValueError("priorities must be finite and >= 0")
        _write(self._sum, self._max, idx + self._n_leaves, pri, self._depth, None)

    def find_prefix_sum(self, values) -> np.ndarray:
        """Leaf indices whose cumulative priority range ``[c_{i-1}, c_i)`` holds each value.

        ``values`` must be finite and >= 0. A value at or above ``total`` (or one that rounding
        pushes past the last leaf) yields the last nonzero leaf, so the result is always a leaf
        ``< capacity`` with nonzero priority. Raises ValueError if the total is 0.
        """
        vals = np.array(values, dtype=np.float64)  # a copy: the descent edits it in place
        shape = vals.shape
        vals = vals.ravel()
        if vals.size and (not np.all(np.isfinite(vals)) or vals.min() < 0):
            raise ValueError("values must be finite and >= 0")
        if not self._sum[1] > 0:
            raise ValueError("cannot search a sum tree whose total priority is 0")
        return (_descend(self._sum, vals, self._depth) - self._n_leaves).reshape(shape)

    def stratified_sample(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """``batch_size`` leaves: ``[0, total)`` cut into equal segments, one uniform draw each."""
        if isinstance(batch_size, bool) or not isinstance(batch_size, int | np.integer):
            raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        vals = _stratified(self._sum[1:2], batch_size, rng.random(batch_size)[None])[0]
        return self.find_prefix_sum(vals)

    def state_dict(self) -> dict:
        """The leaf priorities (a copy); the internal nodes are rebuilt from them on load."""
        return {"capacity": self._capacity, "priorities": self.get(np.arange(self._capacity))}

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict` output; the tree comes back bit-for-bit identical."""
        if int(state["capacity"]) != self._capacity:
            raise ValueError(f"capacity must be {self._capacity}, got {state['capacity']}")
        pri = np.asarray(state["priorities"], dtype=np.float64)
        if pri.shape != (self._capacity,):
            raise ValueError(f"priorities must have shape ({self._capacity},), got {pri.shape}")
        if not np.all(np.isfinite(pri)) or np.any(pri < 0):
            raise ValueError("priorities must be finite and >= 0")
        self._sum[:] = 0.0
        self._sum[self._n_leaves : self._n_leaves + self._capacity] = pri
        self._max[:] = self._sum
        # Whole levels at once; each node is fl(left + right) exactly as incremental set()
        # computes it, so a restored tree matches the saved one bit for bit.
        for level in range(self._depth - 1, -1, -1):
            lo, hi = 1 << level, 2 << level
            self._sum[lo:hi] = self._sum[2 * lo : 2 * hi : 2] + self._sum[2 * lo + 1 : 2 * hi : 2]
            self._max[lo:hi] = np.maximum(
                self._max[2 * lo : 2 * hi : 2], self._max[2 * lo + 1 : 2 * hi : 2]
            )


class SumTreeStack:
    """Sum trees of one capacity kept as the rows of one pair of ``(G, 2P)`` heaps, so that
    every tree's batch of draws, reads or writes is one numpy expression per tree level.

    Why: a lockstep stack of prioritized runs (``dronelib.learn.stacked``) queries and updates
    G trees at every gradient round; one tree at a time costs a few dozen small numpy calls
    each. Each tree keeps working on its own (its heaps become views of its row), and each
    stacked operation is its single-tree counterpart row by row, with the same arithmetic, so
    the results are the same bit for bit.
    """

    def __init__(self, trees: list[SumTree]):
        trees = list(trees)
        if not trees or not all(isinstance(t, SumTree) for t in trees):
            raise ValueError("trees must be a non-empty list of SumTree")
        capacities = sorted({t.capacity for t in trees})
        if len(capacities) != 1:
            raise ValueError(f"trees must share one capacity, got {capacities}")
        first = trees[0]
        self._capacity, self._depth, self._n_leaves = first._capacity, first._depth, first._n_leaves
        self._width = 2 * self._n_leaves  # a power of two: a flat node id is row * width + node
        self._sum = np.stack([t._sum for t in trees])
        self._max = np.stack([t._max for t in trees])
        for g, tree in enumerate(trees):
            tree._sum, tree._max = self._sum[g], self._max[g]
        self._row = np.arange(len(trees), dtype=np.int64)[:, None] * self._width

    def __len__(self) -> int:
        return len(self._sum)

    @property
    def totals(self) -> np.ndarray:
        """(G,) each tree's sum of priorities."""
        return self._sum[:, 1].copy()

    def get(self, indices) -> np.ndarray:
        """(G, B) float64 priorities of each tree's leaves ``indices[g]``."""
        idx = self._check_indices(indices)
        return self._sum.ravel()[idx + self._n_leaves + self._row]

    def set(self, indices, priorities) -> None:
        """Set each tree's leaves ``indices[g]`` to ``priorities[g]`` (both (G, B)); within a
        row the last write wins, as ``SumTree.set`` does."""
        idx = self._check_indices(indices)
        pri = np.asarray(priorities, dtype=np.float64)
        if pri.shape != idx.shape:
            raise ValueError(f"priorities must have shape {idx.shape}, got {pri.shape}")
        if not np.all(np.isfinite(pri)) or np.any(pri < 0):
            raise ValueError("priorities must be finite and >= 0")
        if idx.size == 0:
            return
        keys = (idx + self._n_leaves + self._row).ravel()  # rows never collide
        _write(self._sum.ravel(), self._max.ravel(), keys, pri.ravel(), self._depth, self._width)

    def find_prefix_sum(self, values) -> np.ndarray:
        """(G, B) leaves: row g is ``trees[g].find_prefix_sum(values[g])``."""
        vals = np.array(values, dtype=np.float64)  # a copy: the descent edits it in place
        if vals.ndim != 2 or len(vals) != len(self):
            raise ValueError(f"values must have shape ({len(self)}, B), got {vals.shape}")
        if vals.size and (not np.all(np.isfinite(vals)) or vals.min() < 0):
            raise ValueError("values must be finite and >= 0")
        if not np.all(self._sum[:, 1] > 0):
            raise ValueError("cannot search a sum tree whose total priority is 0")
        return _descend(self._sum.ravel(), vals, self._depth, self._row) - self._n_leaves

    def stratified_sample(self, batch_size: int, rngs) -> np.ndarray:
        """(G, batch_size) leaves: row g is ``trees[g].stratified_sample(batch_size, rngs[g])``
        (each tree's uniforms from its own generator)."""
        if isinstance(batch_size, bool) or not isinstance(batch_size, int | np.integer):
            raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if len(rngs) != len(self):
            raise ValueError(f"rngs must hold one generator per tree ({len(self)})")
        draws = np.stack([rng.random(batch_size) for rng in rngs])
        return self.find_prefix_sum(_stratified(self._sum[:, 1], batch_size, draws))

    def _check_indices(self, indices) -> np.ndarray:
        idx = np.asarray(indices)
        if idx.ndim != 2 or len(idx) != len(self):
            raise ValueError(f"indices must have shape ({len(self)}, B), got {idx.shape}")
        return check_indices(idx, self._capacity).reshape(idx.shape)


# ------------------------------------------------------------------ shared by both classes
def _write(heap_sum, heap_max, keys, priorities, depth: int, width: int | None) -> None:
    """Set the leaves at node ids ``keys`` to ``priorities`` and recompute their ancestors from
    their children; the last write of a repeated key wins. ``width``: with rows of a stack,
    each row's heap size (a key is ``row * width + node``); None for one tree."""
    # np.unique keeps the first occurrence; on the reversed array that is the last write.
    # Numpy's fancy assignment with repeats gives no documented order, hence this step.
    nodes, rev_pos = np.unique(keys[::-1], return_index=True)
    heap_sum[nodes] = priorities[::-1][rev_pos]
    heap_max[nodes] = heap_sum[nodes]
    mask = None if width is None else width - 1  # width is a power of two
    for _ in range(depth):
        if mask is None:
            nodes = nodes >> 1
        else:
            local = nodes & mask
            nodes = nodes - local + (local >> 1)  # the parent, in the same row
        # Sorted keys map to sorted parents, so neighbours suffice to drop duplicates.
        keep = np.empty(nodes.size, dtype=bool)
        keep[0] = True
        np.not_equal(nodes[1:], nodes[:-1], out=keep[1:])
        nodes = nodes[keep]
        left = 2 * nodes if mask is None else nodes + (nodes & mask)  # row * width + 2 * node
        heap_sum[nodes] = heap_sum[left] + heap_sum[left + 1]
        heap_max[nodes] = np.maximum(heap_max[left], heap_max[left + 1])


def _descend(heap_sum, vals, depth: int, row=None) -> np.ndarray:
    """The node (within its row) whose prefix-sum range holds each value of ``vals`` (edited in
    place); ``row``: each value's row offset ``row * width`` in a stack's flat heap (None for
    one tree)."""
    nodes = np.ones(vals.shape, dtype=np.int64)
    for _ in range(depth):
        left = 2 * nodes
        at = left if row is None else left + row
        left_sum = heap_sum[at]
        # Go right only into a nonzero subtree: since a parent > 0 has a child > 0, every
        # node visited stays nonzero, which keeps overshooting values on a real leaf.
        right = (vals >= left_sum) & (heap_sum[at + 1] > 0)
        vals -= np.where(right, left_sum, 0.0)
        nodes = left + right
    return nodes


def _stratified(totals, batch_size: int, draws) -> np.ndarray:
    """(G, B) values: each row's ``[0, total)`` cut into ``batch_size`` equal segments, one
    uniform ``draws`` value in each. The bounds are ``np.linspace(0, total, batch_size + 1)``'s
    (k * (total / batch_size), the last one the total)."""
    bounds = np.arange(batch_size + 1, dtype=np.float64) * (totals / batch_size)[:, None]
    bounds[:, -1] = totals
    return bounds[:, :-1] + draws * (bounds[:, 1:] - bounds[:, :-1])
