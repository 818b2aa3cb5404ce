"""SumTree against brute-force references: cumsum + searchsorted, multinomial frequencies."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from dronelib.learn.sumtree import SumTree, SumTreeStack


def reference_find(leaves: np.ndarray, values: np.ndarray) -> np.ndarray:
    """First leaf whose cumulative sum exceeds each value: leaf i covers [c_{i-1}, c_i)."""
    return np.searchsorted(np.cumsum(leaves), values, side="right")


@st.composite
def trees(draw):
    """A capacity (often not a power of two) and integer priorities, so sums are exact."""
    capacity = draw(st.integers(1, 300))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    zero_frac = draw(st.sampled_from([0.0, 0.3, 0.9]))
    leaves = rng.integers(1, 1000, size=capacity).astype(np.float64)
    leaves[rng.random(capacity) < zero_frac] = 0.0
    # Dyadic scaling keeps every sum exact while giving non-integer priorities.
    leaves *= 2.0 ** draw(st.integers(-30, 30))
    return leaves, rng


def build(leaves: np.ndarray, rng: np.random.Generator) -> SumTree:
    """Reach ``leaves`` through random batched writes with repeats and overwritten values."""
    tree = SumTree(leaves.size)
    noise_idx = rng.integers(0, leaves.size, size=3 * leaves.size)
    tree.set(noise_idx, rng.random(noise_idx.size) * 5.0)
    order = rng.permutation(leaves.size)
    for chunk in np.array_split(order, 3):
        # Each chunk is written twice in one call, garbage first, so the last write must win.
        tree.set(np.concatenate([chunk, chunk]), np.concatenate([leaves[chunk] + 7, leaves[chunk]]))
    return tree


@settings(max_examples=150, deadline=None)
@given(trees())
def test_find_prefix_sum_matches_cumsum_searchsorted(case):
    leaves, rng = case
    tree = build(leaves, rng)
    np.testing.assert_array_equal(tree.get(np.arange(leaves.size)), leaves)
    total = leaves.sum()
    assert tree.total == total
    assert tree.max_priority == leaves.max()
    if total == 0:
        with pytest.raises(ValueError, match="total"):
            tree.find_prefix_sum([0.0])
        return
    cum = np.cumsum(leaves)
    # Random points plus every boundary c_i (< total) and the start 0.
    values = np.concatenate([rng.random(200) * total, cum[cum < total], [0.0]])
    np.testing.assert_array_equal(tree.find_prefix_sum(values), reference_find(leaves, values))
    top = tree.find_prefix_sum([total, np.nextafter(total, 0), total * 10])
    last_nonzero = np.flatnonzero(leaves)[-1]
    assert top[0] == last_nonzero and top[2] == last_nonzero
    assert top[1] < leaves.size and leaves[top[1]] > 0


@pytest.mark.parametrize("capacity", [1, 2, 3, 7, 8, 9, 1000])
def test_query_at_top_of_range_stays_in_bounds_on_nonzero_leaf(capacity):
    rng = np.random.default_rng(capacity)
    tree = SumTree(capacity)
    leaves = rng.random(capacity)
    leaves[-1] = 0.0  # the last real leaf is empty, so only the nonzero rule saves the query
    leaves[0] = 0.5  # and at least one leaf is not
    tree.set(np.arange(capacity), leaves)
    total = tree.total
    queries = [total, np.nextafter(total, 0), np.nextafter(total, np.inf), 2 * total]
    found = tree.find_prefix_sum(queries)
    assert np.all(found < capacity)
    assert np.all(leaves[found] > 0)


def test_rounding_overshoot_inside_subtree_lands_on_nonzero_leaf():
    # Found by random search: here nextafter(total, 0) < total, yet after subtracting the left
    # sums it exceeds what the right subtree holds, and a plain "go right if v >= left" descent
    # ends on padding leaf 7 (>= capacity).
    leaves = np.array([0.007479296517191852, 0.051290119307596055, 0.0, 0.0009752909616287808])
    leaves = np.concatenate([leaves, [0.0, 0.8474489466751813]])
    tree = SumTree(leaves.size)
    tree.set(np.arange(leaves.size), leaves)
    value = np.nextafter(tree.total, 0)
    assert value < tree.total
    found = tree.find_prefix_sum([value])
    assert found[0] == 5


def test_sampling_distribution_matches_priorities_chisquare():
    rng = np.random.default_rng(12345)
    capacity = 37
    leaves = rng.random(capacity) ** 3
    leaves[[3, 10, 36]] = 0.0
    tree = SumTree(capacity)
    tree.set(np.arange(capacity), leaves)
    n = 400_000
    found = tree.find_prefix_sum(rng.random(n) * tree.total)
    counts = np.bincount(found, minlength=capacity)
    assert counts[[3, 10, 36]].sum() == 0
    nz = leaves > 0
    expected = n * leaves[nz] / leaves[nz].sum()
    assert stats.chisquare(counts[nz], expected).pvalue > 1e-3


def test_chisquare_detects_a_wrong_distribution():
    # The same test against slightly wrong probabilities must fail, or it proves nothing.
    rng = np.random.default_rng(12345)
    leaves = rng.random(37) + 0.5
    tree = SumTree(37)
    tree.set(np.arange(37), leaves)
    n = 400_000
    counts = np.bincount(tree.find_prefix_sum(rng.random(n) * tree.total), minlength=37)
    wrong = leaves.copy()
    wrong[0] *= 1.1
    assert stats.chisquare(counts, n * wrong / wrong.sum()).pvalue < 1e-3


def test_stratified_sample_distribution_and_one_draw_per_segment():
    rng = np.random.default_rng(7)
    leaves = rng.random(50)
    leaves[::7] = 0.0
    tree = SumTree(50)
    tree.set(np.arange(50), leaves)
    batch = 64
    draws = np.stack([tree.stratified_sample(batch, rng) for _ in range(4000)])
    # Segment k covers [k, k+1) * total / batch; the leaf found must overlap it.
    cum = np.concatenate([[0.0], np.cumsum(leaves)])
    seg_lo = np.arange(batch) * tree.total / batch
    seg_hi = (np.arange(batch) + 1) * tree.total / batch
    assert np.all(cum[draws + 1] >= seg_lo) and np.all(cum[draws] <= seg_hi)
    counts = np.bincount(draws.ravel(), minlength=50)
    assert counts[leaves == 0].sum() == 0
    nz = leaves > 0
    expected = draws.size * leaves[nz] / leaves[nz].sum()
    # Stratification lowers the variance below multinomial, so this can only be conservative.
    assert stats.chisquare(counts[nz], expected).pvalue > 1e-3


def test_zero_and_tiny_priorities():
    tree = SumTree(5)
    tree.set([0, 1, 2, 3, 4], [0.0, 1e-300, 0.0, 1e-300, 0.0])
    assert tree.total == 2e-300
    assert tree.max_priority == 1e-300
    rng = np.random.default_rng(0)
    found = tree.find_prefix_sum(rng.random(10_000) * tree.total)
    assert set(np.unique(found)) == {1, 3}
    assert set(tree.find_prefix_sum([0.0, 1e-300, 2e-300, 1.0])) <= {1, 3}
    # A tiny leaf next to a huge one is still found on its own sliver of the range.
    tree.set([0, 1, 2, 3, 4], [1e-300, 0.0, 1.0, 0.0, 0.0])
    np.testing.assert_array_equal(tree.find_prefix_sum([0.0, 5e-301, 1e-300, 0.5]), [0, 0, 2, 2])


def test_zero_priority_leaf_never_sampled():
    tree = SumTree(9)
    leaves = np.array([1.0, 0.0, 2.0, 0.0, 0.0, 3.0, 0.0, 1.0, 0.0])
    tree.set(np.arange(9), leaves)
    rng = np.random.default_rng(1)
    found = np.concatenate(
        [tree.find_prefix_sum(rng.random(50_000) * tree.total)]
        + [tree.stratified_sample(256, rng) for _ in range(100)]
    )
    assert np.all(leaves[found] > 0)


def test_empty_tree_cannot_be_searched():
    tree = SumTree(4)
    with pytest.raises(ValueError, match="total"):
        tree.find_prefix_sum([0.0])
    tree.set([1], [2.0])
    tree.set([1], [0.0])
    assert tree.total == 0.0 and tree.max_priority == 0.0
    with pytest.raises(ValueError, match="total"):
        tree.stratified_sample(3, np.random.default_rng(0))


def test_repeated_indices_last_write_wins():
    tree = SumTree(6)
    tree.set([3, 3, 1, 3, 1], [5.0, 7.0, 2.0, 1.5, 4.0])
    np.testing.assert_array_equal(tree.get([0, 1, 2, 3, 4, 5]), [0, 4.0, 0, 1.5, 0, 0])
    assert tree.total == 5.5
    assert tree.max_priority == 4.0
    tree.set([1, 1], [9.0, 0.0])
    assert tree.total == 1.5 and tree.max_priority == 1.5
    np.testing.assert_array_equal(tree.find_prefix_sum([0.0, 1.0, 1.5]), [3, 3, 3])


def test_matches_sequential_single_writes():
    rng = np.random.default_rng(3)
    capacity = 23
    batched, single = SumTree(capacity), np.zeros(capacity)
    for _ in range(200):
        idx = rng.integers(0, capacity, size=rng.integers(1, 40))
        pri = rng.integers(0, 100, size=idx.size).astype(float)
        batched.set(idx, pri)
        for i, p in zip(idx, pri, strict=True):
            single[i] = p
        np.testing.assert_array_equal(batched.get(np.arange(capacity)), single)
        assert batched.total == single.sum() and batched.max_priority == single.max()


def test_root_sum_after_a_million_random_updates():
    rng = np.random.default_rng(2024)
    capacity = 10_007  # prime: non-power-of-two padding
    tree = SumTree(capacity)
    leaves = np.zeros(capacity)
    batch = 1000
    for _ in range(1_000_000 // batch):
        idx = rng.integers(0, capacity, size=batch)
        # Spread over many magnitudes so additions and removals round differently.
        pri = rng.random(batch) * 10.0 ** rng.integers(-8, 8, size=batch)
        tree.set(idx, pri)
        rev_unique, pos = np.unique(idx[::-1], return_index=True)
        leaves[rev_unique] = pri[::-1][pos]
    np.testing.assert_array_equal(tree.get(np.arange(capacity)), leaves)
    assert np.isclose(tree.total, leaves.sum(), rtol=1e-9, atol=0)
    assert tree.max_priority == leaves.max()


def test_state_dict_round_trip_is_bit_identical():
    rng = np.random.default_rng(5)
    tree = SumTree(13)
    for _ in range(20):
        tree.set(rng.integers(0, 13, size=8), rng.random(8))
    copy = SumTree(13)
    copy.load_state_dict(tree.state_dict())
    assert copy.total == tree.total and copy.max_priority == tree.max_priority
    values = rng.random(1000) * tree.total
    np.testing.assert_array_equal(copy.find_prefix_sum(values), tree.find_prefix_sum(values))
    with pytest.raises(ValueError, match="capacity"):
        SumTree(12).load_state_dict(tree.state_dict())


@pytest.mark.parametrize("capacity", [0, -3, 2.5, True, "8"])
def test_bad_capacity(capacity):
    with pytest.raises(ValueError, match="capacity"):
        SumTree(capacity)


def test_bad_inputs_name_the_field():
    tree = SumTree(4)
    with pytest.raises(ValueError, match="priorities"):
        tree.set([0], [-1.0])
    with pytest.raises(ValueError, match="priorities"):
        tree.set([0, 1], [np.nan, 1.0])
    with pytest.raises(ValueError, match="priorities"):
        tree.set([0], [np.inf])
    with pytest.raises(ValueError, match="priorities"):
        tree.set([0, 1], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="indices"):
        tree.set([4], [1.0])
    with pytest.raises(ValueError, match="indices"):
        tree.set([-1], [1.0])
    with pytest.raises(ValueError, match="indices"):
        tree.set([1.0], [1.0])
    with pytest.raises(ValueError, match="indices"):
        tree.get([7])
    tree.set([0], [1.0])
    with pytest.raises(ValueError, match="values"):
        tree.find_prefix_sum([-0.5])
    with pytest.raises(ValueError, match="values"):
        tree.find_prefix_sum([np.nan])
    with pytest.raises(ValueError, match="batch_size"):
        tree.stratified_sample(0, np.random.default_rng(0))
    # A rejected call changes nothing.
    assert tree.total == 1.0


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 300), st.integers(1, 5), st.integers(1, 40), st.integers(0, 2**32 - 1))
def test_a_stack_of_trees_is_each_tree_on_its_own_bit_for_bit(capacity, n_trees, batch, seed):
    rng = np.random.default_rng(seed)
    alone = [SumTree(capacity) for _ in range(n_trees)]
    stacked = [SumTree(capacity) for _ in range(n_trees)]
    for a, s in zip(alone, stacked, strict=True):
        first = rng.integers(0, capacity, size=capacity)
        values = rng.random(capacity) * 3 + 0.01
        a.set(first, values)
        s.set(first, values)
    stack = SumTreeStack(stacked)  # the trees' priorities carry over
    seeds = rng.integers(0, 2**32, size=n_trees)
    rngs_alone = [np.random.default_rng(s) for s in seeds]
    rngs_stack = [np.random.default_rng(s) for s in seeds]
    for _ in range(4):
        drawn = stack.stratified_sample(batch, rngs_stack)
        want = np.stack(
            [t.stratified_sample(batch, r) for t, r in zip(alone, rngs_alone, strict=True)]
        )
        np.testing.assert_array_equal(drawn, want)
        np.testing.assert_array_equal(
            stack.get(drawn), np.stack([t.get(d) for t, d in zip(alone, want, strict=True)])
        )
        # Repeats within a row (the last write wins), and writes of zero.
        idx = rng.integers(0, capacity, size=(n_trees, batch))
        new = rng.random((n_trees, batch)) * rng.choice([0.0, 1e-6, 5.0], size=(n_trees, batch))
        stack.set(idx, new)
        for t, i, p in zip(alone, idx, new, strict=True):
            t.set(i, p)
        for t, s in zip(alone, stacked, strict=True):  # the heaps, sums and maxima alike
            np.testing.assert_array_equal(s.get(np.arange(capacity)), t.get(np.arange(capacity)))
            assert (s.total, s.max_priority) == (t.total, t.max_priority)
        np.testing.assert_array_equal(stack.totals, [t.total for t in alone])
        if min(t.total for t in alone) == 0:
            break


def test_a_stack_of_trees_refuses_bad_input_by_name():
    with pytest.raises(ValueError, match="capacity"):
        SumTreeStack([SumTree(4), SumTree(5)])
    with pytest.raises(ValueError, match="trees"):
        SumTreeStack([])
    stack = SumTreeStack([SumTree(4), SumTree(4)])
    with pytest.raises(ValueError, match="indices"):
        stack.set(np.zeros((3, 2), np.int64), np.ones((3, 2)))
    with pytest.raises(ValueError, match="indices"):
        stack.get(np.full((2, 1), 4))
    with pytest.raises(ValueError, match="priorities"):
        stack.set(np.zeros((2, 1), np.int64), np.full((2, 1), np.nan))
    with pytest.raises(ValueError, match="total"):
        stack.stratified_sample(3, [np.random.default_rng(0)] * 2)
    with pytest.raises(ValueError, match="rngs"):
        stack.stratified_sample(3, [np.random.default_rng(0)])
