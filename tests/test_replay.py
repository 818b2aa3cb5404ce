"""Replay buffers: storage order, sampling, PER weights and schedule, checkpoints, bad input."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from scipy import stats

from dronelib.learn.replay import PrioritizedReplayBuffer, PrioritizedStack, ReplayBuffer

OBS_SHAPE = (3,)


def transitions(start: int, n: int, n_actions: int = 5) -> dict:
    """``n`` transitions numbered ``start ..``: every field is a function of the number."""
    k = np.arange(start, start + n)
    return {
        "obs": np.repeat(k[:, None], 3, axis=1).astype(np.float32),
        "action": k % n_actions,
        "reward": (k * 0.5).astype(np.float32),
        "next_obs": np.repeat(k[:, None] + 1, 3, axis=1).astype(np.float32),
        "terminated": k % 3 == 0,
        "next_mask": (k[:, None] + np.arange(n_actions)) % 2 == 0,
    }


def uniform(capacity=10, **kw) -> ReplayBuffer:
    return ReplayBuffer(capacity, OBS_SHAPE, seed=kw.pop("seed", 0), **kw)


def per(capacity=10, **kw) -> PrioritizedReplayBuffer:
    kw.setdefault("seed", 0)
    kw.setdefault("beta_steps", 100)
    return PrioritizedReplayBuffer(capacity, OBS_SHAPE, **kw)


def stored_numbers(buf: ReplayBuffer) -> np.ndarray:
    return buf.state_dict()["data"]["obs"][:, 0]


@pytest.mark.parametrize("make", [uniform, per])
def test_wrap_around_order(make):
    buf = make(5)
    np.testing.assert_array_equal(buf.add_batch(**transitions(0, 3)), [0, 1, 2])
    assert len(buf) == 3
    np.testing.assert_array_equal(buf.add_batch(**transitions(3, 4)), [3, 4, 0, 1])
    assert len(buf) == 5
    np.testing.assert_array_equal(stored_numbers(buf), [5, 6, 2, 3, 4])
    # A batch longer than the buffer keeps its last `capacity` items, as single adds would.
    np.testing.assert_array_equal(buf.add_batch(**transitions(7, 12)), [4, 0, 1, 2, 3])
    np.testing.assert_array_equal(stored_numbers(buf), [15, 16, 17, 18, 14])
    single = make(5)
    for i in range(19):
        single.add_batch(**transitions(i, 1))
    for key, arr in buf.state_dict()["data"].items():
        np.testing.assert_array_equal(single.state_dict()["data"][key], arr)
    assert len(buf.add_batch(**transitions(0, 0))) == 0 and len(buf) == 5


def test_every_field_round_trips_through_storage():
    buf = uniform(8)
    batch = transitions(0, 8)
    buf.add_batch(**batch)
    out = buf.sample(64)
    for key, value in batch.items():
        np.testing.assert_array_equal(out[key], value[out["indices"]])


def test_uniform_sample_shapes_and_dtypes():
    buf = ReplayBuffer(20, (2, 4), np.int16, 5, mask_shape=(5, 5), store_discount=True, seed=1)
    b = 7
    buf.add_batch(
        np.ones((b, 2, 4), np.int16),
        np.arange(b) * 3,
        np.ones(b),
        np.zeros((b, 2, 4), np.int16),
        np.zeros(b, bool),
        np.ones((b, 5, 5), bool),
        discount=np.full(b, 0.99**3),
    )
    out = buf.sample(32)
    expect = {
        "obs": ((32, 2, 4), np.int16),
        "action": ((32,), np.int64),
        "reward": ((32,), np.float32),
        "next_obs": ((32, 2, 4), np.int16),
        "terminated": ((32,), np.bool_),
        "next_mask": ((32, 5, 5), np.bool_),
        "discount": ((32,), np.float32),
        "indices": ((32,), np.int64),
        "weights": ((32,), np.float32),
    }
    assert set(out) == set(expect)
    for key, (shape, dtype) in expect.items():
        assert out[key].shape == shape and out[key].dtype == dtype, key
    assert np.all(out["weights"] == 1.0)
    assert np.all(out["indices"] < b)
    np.testing.assert_allclose(out["discount"], np.float32(0.99**3))


def test_uniform_sampling_is_uniform_over_stored_slots():
    buf = uniform(50)
    buf.add_batch(**transitions(0, 30))
    idx = np.concatenate([buf.sample(256)["indices"] for _ in range(400)])
    counts = np.bincount(idx, minlength=50)
    assert counts[30:].sum() == 0
    assert stats.chisquare(counts[:30]).pvalue > 1e-3


@pytest.mark.parametrize("make", [uniform, per])
def test_same_seed_same_samples(make):
    def run(seed):
        buf = make(16, seed=seed)
        buf.add_batch(**transitions(0, 12))
        out = []
        for i in range(5):
            s = buf.sample(8)
            buf.update_priorities(s["indices"], np.arange(8.0) - i)
            out.append(s)
            buf.add_batch(**transitions(12 + i, 3))
        return out

    a, b, c = run(3), run(3), run(4)
    for sa, sb in zip(a, b, strict=True):
        for key in sa:
            np.testing.assert_array_equal(sa[key], sb[key])
    assert any(
        not np.array_equal(sa["indices"], sc["indices"]) for sa, sc in zip(a, c, strict=True)
    )


@pytest.mark.parametrize("make", [uniform, per])
def test_draw_then_gather_is_sample_and_adopted_storage_is_used(make):
    # Two buffers of one seed: one samples, the other draws and is gathered from a store it
    # adopted halfway (a slice of a stacked (2, 20, ...) store, as the stacked trainer does).
    a, b = make(16, seed=5), make(16, seed=5)
    stacked = {k: np.zeros((2, 20, *v.shape[1:]), v.dtype) for k, v in b.storage.items()}
    for i in range(6):
        for buf in (a, b):
            buf.add_batch(**transitions(3 * i, 3))
        if i == 2:
            b.adopt_storage({k: v[1, :16] for k, v in stacked.items()})
            assert all(np.shares_memory(b.storage[k], stacked[k]) for k in stacked)
        s, d = a.sample(8), b.draw(8)
        assert set(s) == set(d) | set(b.storage)
        for key in d:
            np.testing.assert_array_equal(s[key], d[key])
        for key, store in b.storage.items() if i < 2 else stacked.items():
            gathered = store[d["indices"]] if i < 2 else store[1, d["indices"]]
            np.testing.assert_array_equal(s[key], gathered)
        a.update_priorities(s["indices"], np.arange(8.0))
        b.update_priorities(d["indices"], np.arange(8.0))
    assert not stacked["obs"][0].any()  # the other slice is untouched
    good = {k: v[0, :16] for k, v in stacked.items()}
    with pytest.raises(ValueError, match="keys"):
        b.adopt_storage({"obs": good["obs"]})
    with pytest.raises(ValueError, match=r"arrays\['reward'\] must be a numpy array of shape"):
        b.adopt_storage(good | {"reward": stacked["reward"][0]})
    frozen = good["action"].copy()
    frozen.flags.writeable = False
    with pytest.raises(ValueError, match="writable"):
        b.adopt_storage(good | {"action": frozen})


def test_per_weights_and_probabilities_equal_brute_force():
    alpha, beta0, eps = 0.7, 0.3, 1e-3
    buf = per(40, alpha=alpha, beta0=beta0, beta_steps=10, eps=eps)
    buf.add_batch(**transitions(0, 25))  # N = 25 of 40 slots
    rng = np.random.default_rng(11)
    td = rng.normal(size=25) * 10.0 ** rng.integers(-3, 2, size=25)
    td[4] = 0.0
    buf.update_priorities(np.arange(25), td)
    p = (np.abs(td) + eps) ** alpha
    prob = p / p.sum()
    for step in range(4):
        beta = beta0 + (1 - beta0) * step / 10
        out = buf.sample(32)
        i = out["indices"]
        w = (25 * prob[i]) ** -beta
        np.testing.assert_allclose(out["weights"], w / w.max(), rtol=1e-6)
        np.testing.assert_allclose(out["probabilities"], prob[i], rtol=1e-12)


def test_per_sampling_distribution_chisquare():
    buf = per(30, alpha=0.6, seed=9, beta_steps=1)
    buf.add_batch(**transitions(0, 24))
    td = np.linspace(-3, 3, 24)
    buf.update_priorities(np.arange(24), td)
    idx = np.concatenate([buf.sample(128)["indices"] for _ in range(1500)])
    counts = np.bincount(idx, minlength=30)
    assert counts[24:].sum() == 0  # unwritten slots have priority 0
    p = (np.abs(td) + 1e-6) ** 0.6
    assert stats.chisquare(counts[:24], idx.size * p / p.sum()).pvalue > 1e-3


def test_new_transitions_get_current_max_priority():
    buf = per(8)
    buf.add_batch(**transitions(0, 3))
    np.testing.assert_array_equal(buf.tree.get([0, 1, 2]), 1.0)  # initial max
    buf.update_priorities([0, 1, 2], [0.5, 3.0, 0.1])
    buf.add_batch(**transitions(3, 2))
    expected_max = (3.0 + 1e-6) ** 0.6
    np.testing.assert_array_equal(buf.tree.get([3, 4]), expected_max)
    # The max is the current one: once the top priority is lowered, new ones follow it down.
    buf.update_priorities([1, 3, 4], [0.2, 0.2, 0.2])
    buf.add_batch(**transitions(5, 1))
    assert buf.tree.get([5])[0] == (0.5 + 1e-6) ** 0.6


def test_update_priorities_repeated_indices_last_wins():
    buf = per(6, alpha=1.0, eps=0.5)
    buf.add_batch(**transitions(0, 6))
    buf.update_priorities([2, 2, 5, 2], [10.0, -3.0, 1.0, -1.5])
    np.testing.assert_array_equal(buf.tree.get([2, 5]), [2.0, 1.5])
    assert buf.tree.total == 4 * 1.0 + 2.0 + 1.5


def test_beta_anneals_linearly_and_reaches_one():
    buf = per(10, beta0=0.4, beta_steps=5)
    buf.add_batch(**transitions(0, 10))
    betas = []
    for _ in range(8):
        betas.append(buf.beta)
        buf.sample(4)
    np.testing.assert_allclose(betas[:6], 0.4 + 0.6 * np.arange(6) / 5, rtol=1e-15)
    assert betas[5:] == [1.0, 1.0, 1.0]
    # At beta = 1 the weights are exactly 1 / (N P_i), normalized.
    buf.update_priorities(np.arange(10), np.arange(10.0))
    out = buf.sample(16)
    p = buf.tree.get(out["indices"])
    np.testing.assert_allclose(out["weights"], p.min() / p, rtol=1e-6)


def test_alpha_zero_is_exactly_uniform():
    buf = per(12, alpha=0.0)
    buf.add_batch(**transitions(0, 12))
    buf.update_priorities(np.arange(12), np.geomspace(1e-8, 1e8, 12))
    np.testing.assert_array_equal(buf.tree.get(np.arange(12)), 1.0)
    out = buf.sample(64)
    np.testing.assert_array_equal(out["probabilities"], 1 / 12)
    np.testing.assert_array_equal(out["weights"], 1.0)


@pytest.mark.parametrize("make", [uniform, per])
def test_state_dict_round_trip_gives_identical_later_samples(make):
    a = make(16, seed=5)
    a.add_batch(**transitions(0, 20))
    for _ in range(3):
        s = a.sample(8)
        a.update_priorities(s["indices"], s["reward"] - 3)
    raw = a.state_dict()
    state = pickle.loads(pickle.dumps(raw))  # as a checkpoint file would
    b = make(16, seed=999)
    b.load_state_dict(state)
    assert len(b) == len(a)
    if isinstance(a, PrioritizedReplayBuffer):
        assert b.beta == a.beta
    for i in range(5):
        sa, sb = a.sample(8), b.sample(8)
        for key in sa:
            np.testing.assert_array_equal(sa[key], sb[key])
        for buf, s in ((a, sa), (b, sb)):
            buf.update_priorities(s["indices"], np.sin(s["indices"] + i))
            buf.add_batch(**transitions(100 + i, 3))
    # The saved state is a copy: later writes to `a` did not reach it.
    c = make(16, seed=0)
    c.load_state_dict(raw)
    np.testing.assert_array_equal(stored_numbers(c), state["data"]["obs"][:, 0])
    assert not np.array_equal(stored_numbers(c), stored_numbers(a))


@pytest.mark.parametrize("make", [uniform, per])
def test_state_dict_keeps_only_the_filled_slots(make):
    a = make(1000, seed=3)
    a.add_batch(**transitions(0, 7))
    a.sample(4)
    state = a.state_dict()
    assert all(len(arr) == 7 for arr in state["data"].values())
    if isinstance(a, PrioritizedReplayBuffer):
        assert state["priorities"].shape == (7,)
    b = make(1000, seed=0)
    b.add_batch(**transitions(50, 20))  # a used buffer: its slots 7.. are cleared on load
    b.load_state_dict(pickle.loads(pickle.dumps(state)))
    for key, arr in a._data.items():
        np.testing.assert_array_equal(b._data[key], arr)
    for buf in (a, b):
        buf.add_batch(**transitions(7, 5))
    sa, sb = a.sample(16), b.sample(16)
    for key in sa:
        np.testing.assert_array_equal(sa[key], sb[key])
    # States saved before (every slot, the tail unwritten) still load.
    legacy = a.state_dict()
    legacy["data"] = {key: arr.copy() for key, arr in a._data.items()}
    if isinstance(a, PrioritizedReplayBuffer):
        legacy["priorities"] = a.tree.state_dict()["priorities"]
    c = make(1000, seed=0)
    c.load_state_dict(legacy)
    np.testing.assert_array_equal(c.sample(16)["indices"], a.sample(16)["indices"])
    with pytest.raises(ValueError, match="shape"):
        c.load_state_dict(legacy | {"data": legacy["data"] | {"obs": np.zeros((5, 3))}})


def test_load_state_dict_rejects_other_configuration():
    state = per(16).state_dict()
    with pytest.raises(ValueError, match="capacity"):
        per(8).load_state_dict(state)
    with pytest.raises(ValueError, match="alpha"):
        per(16, alpha=0.5).load_state_dict(state)
    with pytest.raises(ValueError, match="alpha"):
        per(16).load_state_dict(uniform(16).state_dict())
    with pytest.raises(ValueError, match="obs_dtype"):
        ReplayBuffer(16, OBS_SHAPE, np.float64, seed=0).load_state_dict(uniform(16).state_dict())


@pytest.mark.parametrize("capacity", [0, -5, 2.0, True, None])
@pytest.mark.parametrize("cls", [ReplayBuffer, PrioritizedReplayBuffer])
def test_bad_capacity(cls, capacity):
    kw = {"beta_steps": 10} if cls is PrioritizedReplayBuffer else {}
    with pytest.raises(ValueError, match="capacity"):
        cls(capacity, OBS_SHAPE, seed=0, **kw)


@pytest.mark.parametrize(
    "kw, field",
    [
        ({"alpha": -0.1}, "alpha"),
        ({"alpha": 1.5}, "alpha"),
        ({"alpha": float("nan")}, "alpha"),
        ({"beta0": 1.2}, "beta0"),
        ({"beta_steps": 0}, "beta_steps"),
        ({"eps": 0.0}, "eps"),
        ({"eps": -1e-6}, "eps"),
    ],
)
def test_bad_per_hyperparameters(kw, field):
    with pytest.raises(ValueError, match=field):
        per(10, **kw)


def test_bad_constructor_shapes():
    with pytest.raises(ValueError, match="obs_shape"):
        ReplayBuffer(10, (3, 0), seed=0)
    with pytest.raises(ValueError, match="obs_shape"):
        ReplayBuffer(10, (3.5,), seed=0)
    with pytest.raises(ValueError, match="n_actions"):
        ReplayBuffer(10, OBS_SHAPE, np.float32, 0, seed=0)
    with pytest.raises(ValueError, match="mask_shape"):
        ReplayBuffer(10, OBS_SHAPE, mask_shape=(5, -1), seed=0)


@pytest.mark.parametrize(
    "field, value",
    [
        ("obs", np.zeros((4, 2), np.float32)),
        ("obs", np.zeros((4, 3, 1), np.float32)),
        ("obs", np.zeros((4, 3), np.complex64)),
        ("next_obs", np.zeros((3, 3), np.float32)),
        ("action", np.zeros((4, 1), np.int64)),
        ("action", np.array([0, 1, 2, 5])),
        ("action", np.array([0, 1, -1, 2])),
        ("action", np.zeros(4)),
        ("reward", np.zeros(5)),
        ("reward", np.array([0, np.nan, 0, 0])),
        ("terminated", np.zeros(3, bool)),
        ("terminated", np.array([0.5, 0, 0, 0])),
        ("next_mask", np.ones((4, 4), bool)),
        ("next_mask", np.full((4, 5), 2)),
    ],
)
@pytest.mark.parametrize("make", [uniform, per])
def test_bad_add_batch_names_the_field(make, field, value):
    buf = make(10)
    batch = transitions(0, 4)
    batch[field] = value
    with pytest.raises(ValueError, match=field):
        buf.add_batch(**batch)
    assert len(buf) == 0  # nothing was written


def test_discount_field_rules():
    with pytest.raises(ValueError, match="discount"):
        uniform(10).add_batch(**transitions(0, 2), discount=np.ones(2))
    buf = uniform(10, store_discount=True)
    with pytest.raises(ValueError, match="discount"):
        buf.add_batch(**transitions(0, 2))
    with pytest.raises(ValueError, match="discount"):
        buf.add_batch(**transitions(0, 2), discount=np.ones(3))
    with pytest.raises(ValueError, match="discount"):
        buf.add_batch(**transitions(0, 2), discount=[0.9, 1.5])
    buf.add_batch(**transitions(0, 2), discount=[0.9, 0.81])
    out = buf.sample(32)
    np.testing.assert_array_equal(out["discount"], np.float32([0.9, 0.81])[out["indices"]])


@pytest.mark.parametrize("make", [uniform, per])
def test_bad_sample_and_update(make):
    buf = make(10)
    with pytest.raises(ValueError, match="empty"):
        buf.sample(4)
    buf.add_batch(**transitions(0, 4))
    with pytest.raises(ValueError, match="batch_size"):
        buf.sample(0)
    with pytest.raises(ValueError, match="indices"):
        buf.update_priorities([4], [1.0])  # slot 4 holds no transition yet
    with pytest.raises(ValueError, match="td_errors"):
        buf.update_priorities([0, 1], [1.0])
    with pytest.raises(ValueError, match="td_errors"):
        buf.update_priorities([0], [np.inf])


# ------------------------------------------------------------------ one env step's draws at once
@pytest.mark.parametrize("batch_size", [16, 7])
def test_an_env_steps_batches_drawn_at_once_are_the_draws_one_at_a_time(batch_size):
    # learn.stacked draws a uniform run's batches of one env step in one integers call: the
    # same indices as draw() once per gradient step (PCG64 keeps a pending half-word across
    # calls, so an odd batch size does not shift the stream either).
    at_once, one_by_one = uniform(capacity=4096, seed=3), uniform(capacity=4096, seed=3)
    for step in range(40):
        for b in (at_once, one_by_one):
            b.add_batch(**transitions(step, 5))
        drawn = at_once.generator.integers(0, len(at_once), (3, batch_size))
        for k in range(3):
            np.testing.assert_array_equal(drawn[k], one_by_one.draw(batch_size)["indices"])


def test_a_prioritized_stack_draws_and_updates_as_each_buffer_on_its_own():
    kinds = [
        dict(alpha=a, beta0=b, seed=s) for a, b, s in ((0.0, 0.4, 1), (0.6, 0.4, 2), (1.0, 0.5, 3))
    ]
    alone = [per(64, beta_steps=7, **k) for k in kinds]
    together = [per(64, beta_steps=7, **k) for k in kinds]
    for a, t in zip(alone, together, strict=True):
        a.add_batch(**transitions(0, 40))
        t.add_batch(**transitions(0, 40))
    stack = PrioritizedStack(together)
    rng = np.random.default_rng(0)
    for _ in range(12):  # past beta_steps: the schedule reaches 1 (a power numpy special-cases)
        drawn = stack.draw(16)
        want = [b.draw(16) for b in alone]
        np.testing.assert_array_equal(drawn["indices"], np.stack([w["indices"] for w in want]))
        np.testing.assert_array_equal(drawn["weights"], np.stack([w["weights"] for w in want]))
        assert drawn["weights"].dtype == np.float32
        td = rng.normal(size=(3, 16)).astype(np.float32)
        stack.update_priorities(drawn["indices"], td)
        for b, i, e in zip(alone, drawn["indices"], td, strict=True):
            b.update_priorities(i, e)
        for a, t in zip(alone, together, strict=True):
            np.testing.assert_array_equal(a.tree.get(np.arange(64)), t.tree.get(np.arange(64)))
            assert a.beta == t.beta
    # Each buffer still works on its own, on the stack's trees.
    np.testing.assert_array_equal(together[1].draw(5)["indices"], alone[1].draw(5)["indices"])
    with pytest.raises(ValueError, match="td_errors"):
        stack.update_priorities(drawn["indices"], np.full((3, 16), np.inf))
    with pytest.raises(ValueError, match="written slots"):
        stack.update_priorities(np.full((3, 1), 50), np.ones((3, 1)))
    with pytest.raises(ValueError, match="buffers"):
        PrioritizedStack([uniform(64)])
