"""Replay buffers for DQN (STUDY.md, 5.1) and proportional prioritized replay (5.2).

Storage is separate from sampling: :class:`ReplayBuffer` keeps transitions in preallocated
numpy arrays and samples uniformly; :class:`PrioritizedReplayBuffer` keeps the same storage and
samples through a :class:`~dronelib.learn.sumtree.SumTree`.

A transition stores ``terminated``, not ``truncated``: a transition cut by a time limit still
bootstraps from ``next_obs``, so the learner's target is
``reward + discount * (1 - terminated) * max_{a valid in next_mask} Q(next_obs, a)``.
``discount`` is stored per transition only with ``store_discount=True`` (n-step returns, where
it is ``gamma**k``); otherwise the learner applies its own ``gamma``.

Both buffers draw from their own ``numpy.random.Generator``, saved by ``state_dict`` with the
arrays, so a run restored from a checkpoint samples exactly what the uninterrupted run would.
``state_dict`` keeps only the filled slots (``[0, len)``): a checkpoint of a short run with a
large ``capacity`` stays small.
"""

from __future__ import annotations

import numpy as np

from dronelib.common.checks import check_indices, check_int
from dronelib.learn.sumtree import SumTree, SumTreeStack

_FIELDS = ("obs", "action", "reward", "next_obs", "terminated", "next_mask")


def _check_shape(shape, name: str) -> tuple[int, ...]:
    if isinstance(shape, int | np.integer) and not isinstance(shape, bool):
        shape = (shape,)
    try:
        dims = tuple(shape)
    except TypeError:
        raise ValueError(f"{name} must be a tuple of ints >= 1, got {shape!r}") from None
    for d in dims:
        if isinstance(d, bool) or not isinstance(d, int | np.integer) or d < 1:
            raise ValueError(f"{name} must be a tuple of ints >= 1, got {shape!r}")
    return tuple(int(d) for d in dims)


def _check_unit(value, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number in [0, 1], got {value!r}") from None
    if not 0.0 <= v <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {value!r}")
    return v


def _batch_shape(shape: tuple[int, ...], b="B") -> str:
    return "(" + ", ".join(map(str, (b, *shape))) + ")"


def _check_bool_array(arr, name: str) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.dtype != np.bool_:
        if arr.dtype.kind not in "iu" or not np.all((arr == 0) | (arr == 1)):
            raise ValueError(f"{name} must be bool (or 0/1 integers), got dtype {arr.dtype}")
        arr = arr.astype(np.bool_)
    return arr


class ReplayBuffer:
    """Uniform replay over a circular store of ``capacity`` transitions.

    ``mask_shape`` is the shape of one action mask, ``(n_actions,)`` by default; a joint shape
    such as ``(5, 5)`` for two drones is accepted, and then ``action`` is the row-major flat
    index into it. ``seed`` is required (``None`` asks for fresh OS entropy) so that a seeded
    study is reproducible by construction.
    """

    def __init__(
        self,
        capacity: int,
        obs_shape,
        obs_dtype=np.float32,
        n_actions: int = 5,
        *,
        mask_shape=None,
        store_discount: bool = False,
        seed,
    ):
        self._capacity = check_int("capacity", capacity, 1)
        self._obs_shape = _check_shape(obs_shape, "obs_shape")
        try:
            self._obs_dtype = np.dtype(obs_dtype)
        except TypeError:
            raise ValueError(f"obs_dtype must be a numpy dtype, got {obs_dtype!r}") from None
        n_actions = check_int("n_actions", n_actions, 1)
        self._mask_shape = (
            (n_actions,) if mask_shape is None else _check_shape(mask_shape, "mask_shape")
        )
        self._n_flat_actions = int(np.prod(self._mask_shape))
        if not isinstance(store_discount, bool):
            raise ValueError(f"store_discount must be a bool, got {store_discount!r}")
        self._store_discount = store_discount
        self._rng = np.random.default_rng(seed)
        cap = self._capacity
        self._data = {
            "obs": np.zeros((cap, *self._obs_shape), dtype=self._obs_dtype),
            "action": np.zeros(cap, dtype=np.int64),
            "reward": np.zeros(cap, dtype=np.float32),
            "next_obs": np.zeros((cap, *self._obs_shape), dtype=self._obs_dtype),
            "terminated": np.zeros(cap, dtype=np.bool_),
            "next_mask": np.zeros((cap, *self._mask_shape), dtype=np.bool_),
        }
        if store_discount:
            self._data["discount"] = np.zeros(cap, dtype=np.float32)
        self._next = 0  # slot the next transition goes to
        self._size = 0

    @property
    def capacity(self) -> int:
        """Maximum number of transitions kept."""
        return self._capacity

    def __len__(self) -> int:
        """Number of transitions stored (at most ``capacity``)."""
        return self._size

    def _validate_batch(self, obs, action, reward, next_obs, terminated, next_mask, discount):
        obs = np.asarray(obs)
        if obs.ndim != 1 + len(self._obs_shape) or obs.shape[1:] != self._obs_shape:
            raise ValueError(
                f"obs must have shape {_batch_shape(self._obs_shape)}, got {obs.shape}"
            )
        b = obs.shape[0]
        next_obs = np.asarray(next_obs)
        if next_obs.shape != obs.shape:
            raise ValueError(f"next_obs must have shape {obs.shape}, got {next_obs.shape}")
        for name, arr in (("obs", obs), ("next_obs", next_obs)):
            # Refuse e.g. floats into an int store, which assignment would silently truncate.
            if not np.can_cast(arr.dtype, self._obs_dtype, casting="same_kind"):
                raise ValueError(
                    f"{name} of dtype {arr.dtype} cannot be stored as {self._obs_dtype}"
                )
        action = np.asarray(action)
        if action.shape != (b,):
            raise ValueError(f"action must have shape ({b},), got {action.shape}")
        if b and action.dtype.kind not in "iu":
            raise ValueError(f"action must be integers, got dtype {action.dtype}")
        if b and (action.min() < 0 or action.max() >= self._n_flat_actions):
            raise ValueError(f"action must be in [0, {self._n_flat_actions})")
        reward = np.asarray(reward, dtype=np.float32)
        if reward.shape != (b,):
            raise ValueError(f"reward must have shape ({b},), got {reward.shape}")
        if not np.all(np.isfinite(reward)):
            raise ValueError("reward must be finite")
        terminated = _check_bool_array(terminated, "terminated")
        if terminated.shape != (b,):
            raise ValueError(f"terminated must have shape ({b},), got {terminated.shape}")
        next_mask = _check_bool_array(next_mask, "next_mask")
        if next_mask.shape != (b, *self._mask_shape):
            raise ValueError(
                f"next_mask must have shape {_batch_shape(self._mask_shape, b)}, "
                f"got {next_mask.shape}"
            )
        batch = {
            "obs": obs,
            "action": action,
            "reward": reward,
            "next_obs": next_obs,
            "terminated": terminated,
            "next_mask": next_mask,
        }
        if self._store_discount:
            if discount is None:
                raise ValueError("discount is required: the buffer was made with store_discount")
            discount = np.asarray(discount, dtype=np.float32)
            if discount.shape != (b,):
                raise ValueError(f"discount must have shape ({b},), got {discount.shape}")
            if not np.all((discount >= 0) & (discount <= 1)):
                raise ValueError("discount must be in [0, 1]")
            batch["discount"] = discount
        elif discount is not None:
            raise ValueError("discount given, but the buffer was made without store_discount")
        return batch

    def add_batch(
        self, obs, action, reward, next_obs, terminated, next_mask, discount=None
    ) -> np.ndarray:
        """Append a batch of transitions (leading axis B), overwriting the oldest when full.

        Returns the slots written, in batch order. If ``B > capacity`` only the last
        ``capacity`` transitions are kept, as ``B`` single adds would leave.
        """
        batch = self._validate_batch(obs, action, reward, next_obs, terminated, next_mask, discount)
        b = batch["obs"].shape[0]
        cap = self._capacity
        if b > cap:
            # The first b - cap would be overwritten within this very call.
            self._next = (self._next + b - cap) % cap
            batch = {k: v[b - cap :] for k, v in batch.items()}
            b = cap
        start = self._next
        first = min(b, cap - start)  # slices, not fancy indexing: big obs copy much faster
        for key, value in batch.items():
            store = self._data[key]
            store[start : start + first] = value[:first]
            store[: b - first] = value[first:]
        slots = (start + np.arange(b)) % cap
        self._next = (start + b) % cap
        self._size = min(self._size + b, cap)
        return slots

    def _gather(self, indices: np.ndarray) -> dict:
        out = {key: arr[indices] for key, arr in self._data.items()}
        out["indices"] = indices
        return out

    def _check_sample(self, batch_size) -> int:
        batch_size = check_int("batch_size", batch_size, 1)
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        return batch_size

    def sample(self, batch_size: int) -> dict:
        """``batch_size`` transitions drawn uniformly with replacement.

        Keys: the stored fields (obs, action, reward, next_obs, terminated, next_mask and,
        if stored, discount), ``indices`` (int64 slots) and ``weights`` (float32 ones).
        """
        drawn = self.draw(batch_size)
        return self._gather(drawn.pop("indices")) | drawn

    def draw(self, batch_size: int) -> dict:
        """What ``sample`` draws, without the transitions: ``indices`` and ``weights`` (and
        whatever else ``sample`` adds), from the same generator, so ``sample`` is ``draw`` then
        a gather of ``indices``. For a caller that gathers many buffers' batches at once from a
        store of its own (``adopt_storage``)."""
        batch_size = self._check_sample(batch_size)
        indices = self._rng.integers(0, self._size, size=batch_size, dtype=np.int64)
        return {"indices": indices, "weights": np.ones(batch_size, dtype=np.float32)}

    @property
    def generator(self) -> np.random.Generator:
        """The generator ``draw`` and ``sample`` draw from (``learn.stacked`` draws a run's
        uniform batches of one env step from it at once)."""
        return self._rng

    @property
    def storage(self) -> dict[str, np.ndarray]:
        """The arrays that hold the transitions, one per field (slot ``i`` of each is
        transition ``i``); read-only use."""
        return dict(self._data)

    def adopt_storage(self, arrays: dict[str, np.ndarray]) -> None:
        """Keep the transitions in ``arrays`` from now on: one writable array per field of
        ``storage``, each of its shape and dtype (e.g. views into one stacked store of many
        buffers, which ``dronelib.learn.stacked`` gathers in one go). What is stored is copied
        over (slots ``[0, len)``, the filled ones: a fresh 100k-slot store is then not touched
        page by page before it is written); nothing else changes."""
        if not isinstance(arrays, dict) or set(arrays) != set(self._data):
            raise ValueError(f"arrays must be a dict with the keys {sorted(self._data)}")
        for key, old in self._data.items():
            new = arrays[key]
            if not isinstance(new, np.ndarray) or new.shape != old.shape or new.dtype != old.dtype:
                raise ValueError(
                    f"arrays[{key!r}] must be a numpy array of shape {old.shape} and dtype "
                    f"{old.dtype}, got {getattr(new, 'shape', type(new))} "
                    f"{getattr(new, 'dtype', '')}"
                )
            if not new.flags.writeable:
                raise ValueError(f"arrays[{key!r}] must be writable")
        for key, old in self._data.items():
            arrays[key][: self._size] = old[: self._size]
            self._data[key] = arrays[key]

    def update_priorities(self, indices, td_errors) -> None:
        """No-op for uniform replay (checked like PER's), so one learner drives either buffer."""
        self._check_update(indices, td_errors)

    def _check_update(self, indices, td_errors) -> tuple[np.ndarray, np.ndarray]:
        idx = check_indices(indices, self._size if self._size else 1)
        if self._size == 0 and idx.size:
            raise ValueError("indices must be written slots, and the buffer is empty")
        td = np.asarray(td_errors, dtype=np.float64).ravel()
        if td.shape != idx.shape:
            raise ValueError(f"td_errors must have shape {idx.shape}, got {td.shape}")
        if not np.all(np.isfinite(td)):
            raise ValueError("td_errors must be finite")
        return idx, td

    def _config(self) -> dict:
        return {
            "capacity": self._capacity,
            "obs_shape": self._obs_shape,
            "obs_dtype": self._obs_dtype.str,
            "mask_shape": self._mask_shape,
            "store_discount": self._store_discount,
        }

    def state_dict(self) -> dict:
        """Copies of the filled part of the arrays (slots ``[0, len)``, in slot order), the
        write position and the generator state."""
        return {
            "config": self._config(),
            "data": {key: arr[: self._size].copy() for key, arr in self._data.items()},
            "next": self._next,
            "size": self._size,
            "rng": self._rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict` output into a buffer built with the same configuration.

        Everything is checked before anything is written, so a rejected state leaves the
        buffer as it was.
        """
        self._apply_state(self._check_state(state))

    def _check_state(self, state: dict) -> dict:
        saved_config = state["config"]
        for key, value in self._config().items():
            saved = saved_config.get(key, "<missing>")
            if isinstance(value, tuple) and isinstance(saved, list | tuple):
                saved = tuple(saved)
            if saved != value:
                raise ValueError(f"{key} must be {value!r} to load this state, got {saved!r}")
        if set(state["data"]) != set(self._data):
            raise ValueError(f"data must have the fields {sorted(self._data)}")
        size = check_int("size", state["size"], 0)
        if size > self._capacity:
            raise ValueError(f"size must be <= {self._capacity}, got {size}")
        data = {}
        for key, arr in self._data.items():
            saved = np.asarray(state["data"][key])
            # The filled slots; states from before kept every slot (the tail is unwritten).
            if saved.shape == arr.shape:
                saved = saved[:size]
            if saved.shape != (size, *arr.shape[1:]):
                want = (size, *arr.shape[1:])
                raise ValueError(f"data[{key!r}] must have shape {want}, got {saved.shape}")
            data[key] = saved
        nxt = check_int("next", state["next"], 0)
        if nxt >= self._capacity:
            raise ValueError(f"next must be < {self._capacity}, got {nxt}")
        if size < self._capacity and nxt != size:
            raise ValueError(f"next must equal size ({size}) until the buffer fills, got {nxt}")
        rng_state = state["rng"]
        kind = type(self._rng.bit_generator).__name__
        if rng_state.get("bit_generator") != kind:
            raise ValueError(f"rng must be a {kind} state, got {rng_state.get('bit_generator')!r}")
        return {"data": data, "size": size, "next": nxt, "rng": rng_state}

    def _apply_state(self, checked: dict) -> None:
        size = checked["size"]
        for key, arr in self._data.items():
            arr[:size] = checked["data"][key]
            arr[size:] = 0  # unwritten, as in the buffer that was saved
        self._size = checked["size"]
        self._next = checked["next"]
        self._rng.bit_generator.state = checked["rng"]


class PrioritizedReplayBuffer(ReplayBuffer):
    """Proportional prioritized replay (Schaul et al. 2016) over :class:`ReplayBuffer` storage.

    Priority ``p_i = (|td_i| + eps) ** alpha``; new transitions get the current maximum
    priority (1.0 while the buffer is empty). ``sample`` is stratified: ``[0, total)`` is cut
    into ``batch_size`` equal segments with one uniform draw in each. Importance weights are
    ``(N * P_i) ** -beta`` divided by the batch's largest.

    Beta annealing: ``beta`` is a function of the number of ``sample`` calls made so far,
    ``t``: ``beta0 + (1 - beta0) * min(1, t / beta_steps)``. The first call uses ``beta0``, the
    call after ``beta_steps`` calls and every later one uses exactly 1. The counter is part of
    ``state_dict``, so a resumed run continues the schedule. ``alpha = 0`` gives every stored
    transition priority exactly 1, i.e. uniform probabilities.
    """

    def __init__(
        self,
        capacity: int,
        obs_shape,
        obs_dtype=np.float32,
        n_actions: int = 5,
        *,
        mask_shape=None,
        store_discount: bool = False,
        seed,
        alpha: float = 0.6,
        beta0: float = 0.4,
        beta_steps: int,
        eps: float = 1e-6,
    ):
        super().__init__(
            capacity,
            obs_shape,
            obs_dtype,
            n_actions,
            mask_shape=mask_shape,
            store_discount=store_discount,
            seed=seed,
        )
        self._alpha = _check_unit(alpha, "alpha")
        self._beta0 = _check_unit(beta0, "beta0")
        self._beta_steps = check_int("beta_steps", beta_steps, 1)
        try:
            self._eps = float(eps)
        except (TypeError, ValueError):
            raise ValueError(f"eps must be a finite number > 0, got {eps!r}") from None
        if not (np.isfinite(self._eps) and self._eps > 0):
            raise ValueError(f"eps must be a finite number > 0, got {eps!r}")
        self._tree = SumTree(self._capacity)
        self._n_samples = 0  # sample() calls so far: the clock of the beta schedule

    @property
    def alpha(self) -> float:
        """Priority exponent."""
        return self._alpha

    @property
    def beta(self) -> float:
        """Importance-weight exponent the next ``sample`` call will use."""
        frac = self._n_samples / self._beta_steps
        return 1.0 if frac >= 1.0 else self._beta0 + (1.0 - self._beta0) * frac

    @property
    def tree(self) -> SumTree:
        """The sum tree of priorities (read it; writing it bypasses the buffer's checks)."""
        return self._tree

    def priorities(self, td_errors) -> np.ndarray:
        """``(|td| + eps) ** alpha`` as float64."""
        return (np.abs(np.asarray(td_errors, dtype=np.float64)) + self._eps) ** self._alpha

    def add_batch(
        self, obs, action, reward, next_obs, terminated, next_mask, discount=None
    ) -> np.ndarray:
        """As :meth:`ReplayBuffer.add_batch`; the new slots get the current max priority."""
        priority = self._tree.max_priority if self._size else 1.0
        slots = super().add_batch(obs, action, reward, next_obs, terminated, next_mask, discount)
        self._tree.set(slots, priority)
        return slots

    def sample(self, batch_size: int) -> dict:
        """Stratified proportional sample; ``weights`` are float32 importance weights.

        Also returns ``probabilities`` (float64 ``P_i``) and advances the beta schedule.
        """
        drawn = self.draw(batch_size)
        return self._gather(drawn.pop("indices")) | drawn

    def draw(self, batch_size: int) -> dict:
        """``sample`` without the transitions (see ``ReplayBuffer.draw``): ``indices``,
        ``weights`` and ``probabilities``; it advances the beta schedule as ``sample`` does."""
        batch_size = self._check_sample(batch_size)
        beta = self.beta
        indices = self._tree.stratified_sample(batch_size, self._rng)
        p = self._tree.get(indices)
        # (N P_i)^-beta / max_j (N P_j)^-beta = (p_i / p_min)^-beta: N and the total cancel,
        # which keeps tiny priorities from underflowing.
        weights = (p / p.min()) ** -beta
        self._n_samples += 1
        return {
            "indices": indices,
            "weights": weights.astype(np.float32),
            "probabilities": p / self._tree.total,
        }

    def update_priorities(self, indices, td_errors) -> None:
        """Set ``(|td| + eps) ** alpha`` at ``indices``; with repeats the last one wins."""
        idx, td = self._check_update(indices, td_errors)
        self._tree.set(idx, self.priorities(td))

    def _config(self) -> dict:
        config = super()._config()
        config.update(
            alpha=self._alpha, beta0=self._beta0, beta_steps=self._beta_steps, eps=self._eps
        )
        return config

    def state_dict(self) -> dict:
        """The uniform buffer's state plus the priorities and the beta clock."""
        state = super().state_dict()
        state["priorities"] = self._tree.get(np.arange(self._size))  # 0 on the other slots
        state["n_samples"] = self._n_samples
        return state

    def _check_state(self, state: dict) -> dict:
        checked = super()._check_state(state)
        pri = np.asarray(state["priorities"], dtype=np.float64)
        size = checked["size"]
        if pri.shape not in ((size,), (self._capacity,)):
            raise ValueError(f"priorities must have shape ({size},), got {pri.shape}")
        if not np.all(np.isfinite(pri)) or np.any(pri < 0):
            raise ValueError("priorities must be finite and >= 0")
        # Before the buffer first fills, slots [size, capacity) are unwritten (states from
        # before kept every slot).
        if np.any(pri[size:] != 0):
            raise ValueError("priorities must be 0 on slots that hold no transition")
        full = np.zeros(self._capacity, dtype=np.float64)
        full[:size] = pri[:size]
        checked["priorities"] = full
        checked["n_samples"] = check_int("n_samples", state["n_samples"], 0)
        return checked

    def _apply_state(self, checked: dict) -> None:
        super()._apply_state(checked)
        self._tree.load_state_dict(
            {"capacity": self._capacity, "priorities": checked["priorities"]}
        )
        self._n_samples = checked["n_samples"]


class PrioritizedStack:
    """Prioritized buffers of one capacity that draw and update together (``learn.stacked``'s
    lockstep runs): their sum trees become one ``SumTreeStack``, so a round's draws and
    priority updates for all of them are one numpy expression per tree level.

    Each buffer draws from its own generator and advances its own beta schedule, so row g of
    ``draw`` and ``update_priorities`` is exactly ``buffers[g].draw`` and
    ``buffers[g].update_priorities``; each buffer still works on its own too.
    """

    def __init__(self, buffers: list[PrioritizedReplayBuffer]):
        buffers = list(buffers)
        if not buffers or not all(isinstance(b, PrioritizedReplayBuffer) for b in buffers):
            raise ValueError("buffers must be a non-empty list of PrioritizedReplayBuffer")
        self._buffers = buffers
        self._trees = SumTreeStack([b.tree for b in buffers])
        self._alpha = np.array([b.alpha for b in buffers])
        self._eps = np.array([b._eps for b in buffers])[:, None]

    def draw(self, batch_size: int) -> dict:
        """(G, batch_size) ``indices`` and float32 ``weights``: row g is what
        ``buffers[g].draw(batch_size)`` returns."""
        for b in self._buffers:
            b._check_sample(batch_size)
        betas = np.array([b.beta for b in self._buffers])
        indices = self._trees.stratified_sample(batch_size, [b._rng for b in self._buffers])
        p = self._trees.get(indices)
        weights = _power_by_row(p / p.min(axis=1, keepdims=True), -betas)
        for b in self._buffers:
            b._n_samples += 1
        return {"indices": indices, "weights": weights.astype(np.float32)}

    def update_priorities(self, indices, td_errors) -> None:
        """Row g: ``buffers[g].update_priorities(indices[g], td_errors[g])``."""
        idx = self._trees._check_indices(indices)
        sizes = np.array([len(b) for b in self._buffers])
        if idx.size and np.any(idx.max(axis=1) >= sizes):
            raise ValueError("indices must be written slots of each buffer")
        td = np.asarray(td_errors, dtype=np.float64)
        if td.shape != idx.shape:
            raise ValueError(f"td_errors must have shape {idx.shape}, got {td.shape}")
        if not np.all(np.isfinite(td)):
            raise ValueError("td_errors must be finite")
        self._trees.set(idx, _power_by_row(np.abs(td) + self._eps, self._alpha))


def _power_by_row(base: np.ndarray, exponents: np.ndarray) -> np.ndarray:
    """``base[g] ** exponents[g]`` with each distinct exponent applied as a scalar, as a single
    buffer applies its own (numpy computes some scalar powers, such as ``** -1``, by other
    means than an array of exponents)."""
    out = np.empty_like(base)
    for e in np.unique(exponents):
        rows = exponents == e
        out[rows] = base[rows] ** float(e)
    return out
