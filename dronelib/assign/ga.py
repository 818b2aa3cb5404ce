"""Packet distribution with a genetic algorithm (paper Section 5.5, STUDY.md "GA packet
distribution").

A scenario is n drone starts and n packets, packet j going to delivery point j. A chromosome is
a permutation ``perm``: drone i carries packet ``perm[i]``. Every drone runs the same frozen
single-drone policy; the GA searches the n! assignments for the one with the highest fitness.

Fitness
    The mean discounted return (``sum_{t<T} gamma^t r_t``, as in ``dronelib.env.rollout``) of K
    rollouts of the policy in the multi-agent env. All not-yet-evaluated chromosomes of a
    generation are simulated together as one batched ``DeliveryEnv`` (chromosomes x K episodes).
    Fitness values are cached by permutation, so a chromosome seen before is never simulated
    again.

Common random numbers
    Rollout k of every chromosome, in every generation, uses the same drift draws
    ``noise[t, k, i]`` (passed to ``DeliveryEnv.step``), drawn once from the seed. Fitness is then
    a deterministic function of the permutation (for a deterministic policy): the cache is exact
    rather than a frozen first sample, and two chromosomes are compared on the same K noise
    streams, which removes most of the noise from their difference. The price: the GA optimizes
    the average over these K streams, so the winner's fitness is biased upwards; judge it on
    fresh rollouts (``dronelib.assign.baselines.evaluate_assignments``) or exact values. A
    stochastic policy's own random choices are not covered.

Operators
    Rank-based parent selection (probability proportional to the fitness rank), order-one
    crossover (OX1, keeps permutations valid), single-swap mutation, and elitism; each is a pure
    function, batched over rows of an (m, n) array.

Policies
    ``policy`` is an object with ``act(env) -> (B, n)`` (a learned single-drone policy applied to
    each drone), or a factory ``policy(env) -> such an object`` called on each freshly reset
    batched env (``dronelib.solve.table_policy.exact_policy`` is one).
    ``TablePolicy.optimal`` is the exact policy solved once for a fixed set of tasks, so it
    serves every assignment of a scenario without re-solving; it is the cheap policy that the
    tests and the timing benchmark use.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import rankdata

from dronelib.assign.scenario import Scenario, assigned_env, is_permutation, scenario_config
from dronelib.common.checks import check_bool, check_float, check_int
from dronelib.env.delivery import DeliveryConfig, DeliveryEnv
from dronelib.env.rollout import rollout

MAX_EPISODES = 8192  # episodes per batched env before fitness evaluation is split into chunks


# ------------------------------------------------------------------------------ fitness
def policy_for(policy, env: DeliveryEnv):
    """The policy object to run on ``env``: ``policy`` itself, or ``policy(env)`` for a factory."""
    if isinstance(policy, type) or not callable(getattr(policy, "act", None)):
        return policy(env)
    return policy


def common_noise(env_config: DeliveryConfig, streams: int, n: int, seed) -> np.ndarray:
    """(T, streams, n) drift draws shared by every chromosome (common random numbers)."""
    return np.random.default_rng(seed).random((env_config.horizon, streams, n))


def _noise_seed(seed: int) -> list[int]:
    # The noise and the GA's operators draw from separate streams of the same seed, so that
    # ``fitness(..., seed)`` reproduces the fitness values of ``evolve`` with that seed.
    return [int(seed), 1]


def simulate(
    scenario: Scenario,
    perms: np.ndarray,
    policy,
    env_config: DeliveryConfig,
    noise: np.ndarray,
    max_episodes: int = MAX_EPISODES,
) -> np.ndarray:
    """(m, K) returns of the m assignments ``perms`` on the K noise streams of ``noise``.

    One batched env of m x K episodes (split into chunks above ``max_episodes``); episode (c, k)
    starts from the scenario's starts with packets and delivery points permuted by ``perms[c]``.
    """
    perms = np.atleast_2d(np.asarray(perms))
    if not np.issubdtype(perms.dtype, np.integer):
        raise ValueError(f"perms must be integer permutations, got dtype {perms.dtype}")
    if perms.shape[1] != scenario.n or not is_permutation(perms):
        raise ValueError(f"perms must be rows of permutations of 0..{scenario.n - 1}")
    cfg = scenario_config(env_config, scenario.n, scenario.shared_cells)
    k = noise.shape[1]
    out = np.empty((len(perms), k))
    per_chunk = max(1, max_episodes // k)
    for lo in range(0, len(perms), per_chunk):
        chunk = perms[lo : lo + per_chunk]
        env = assigned_env(cfg, scenario, np.repeat(chunk, k, axis=0))  # episode c * K + k
        stream = np.tile(np.arange(k), len(chunk))
        returns = rollout(env, policy_for(policy, env), noise=noise, streams=stream).returns
        out[lo : lo + len(chunk)] = returns.reshape(len(chunk), k)
    return out


def fitness(
    scenario: Scenario,
    perms: np.ndarray,
    policy,
    env_config: DeliveryConfig,
    rollouts: int = 8,
    seed: int = 0,
) -> np.ndarray:
    """(m,) GA fitness of each assignment: its mean return over ``rollouts`` common noise streams.

    The same function (and the same noise for the same seed) that ``evolve`` uses, uncached.
    """
    cfg = scenario_config(env_config, scenario.n, scenario.shared_cells)
    noise = common_noise(cfg, rollouts, scenario.n, _noise_seed(seed))
    return simulate(scenario, perms, policy, cfg, noise).mean(axis=1)


# ------------------------------------------------------------------------------ operators
def order_one_crossover_at(parent_a: np.ndarray, parent_b: np.ndarray, start, stop) -> np.ndarray:
    """OX1 with given cut points: ``child[start:stop] = a[start:stop]``; the other positions,
    from ``stop`` onwards cyclically, get b's remaining genes in b's order read from ``stop``.

    ``parent_a``, ``parent_b``: (n,) or (m, n); ``start``, ``stop``: scalars or (m,), with
    ``0 <= start < stop <= n``.
    """
    a, b = np.atleast_2d(parent_a), np.atleast_2d(parent_b)
    m, n = a.shape
    start = np.broadcast_to(np.asarray(start, np.int64), (m,))
    stop = np.broadcast_to(np.asarray(stop, np.int64), (m,))
    if np.any(start < 0) or np.any(stop > n) or np.any(start >= stop):
        raise ValueError("cut points need 0 <= start < stop <= n")
    rows = np.arange(m)[:, None]
    # Work in coordinates rotated so that position ``stop`` comes first: the slice of a then
    # sits at the end, and the free positions are the first n - length, filled in b's order.
    rot = (stop[:, None] + np.arange(n)) % n
    a_rot, b_rot = a[rows, rot], b[rows, rot]
    length = (stop - start)[:, None]
    in_slice = np.arange(n) >= n - length
    taken = np.zeros((m, n), bool)
    taken[np.broadcast_to(rows, (m, n))[in_slice], a_rot[in_slice]] = True
    # A stable sort on "taken" moves b's free genes to the front, keeping their order.
    order = np.argsort(taken[rows, b_rot], axis=1, kind="stable")
    child_rot = np.where(in_slice, a_rot, b_rot[rows, order])
    child = np.empty_like(a)
    child[rows, rot] = child_rot
    return child.reshape(np.shape(parent_a))


def order_one_crossover(parent_a: np.ndarray, parent_b: np.ndarray, rng) -> np.ndarray:
    """Order-one crossover (OX1) with random cut points: a child per row of (n,) or (m, n)
    parents, a valid permutation that keeps a random contiguous, non-empty slice of parent a."""
    a = np.atleast_2d(parent_a)
    m, n = a.shape
    # Two distinct cut points out of 0..n: a slice of length 1..n, uniform over the C(n+1, 2).
    cuts = np.sort(np.argsort(rng.random((m, n + 1)), axis=1)[:, :2], axis=1)
    child = order_one_crossover_at(a, np.atleast_2d(parent_b), cuts[:, 0], cuts[:, 1])
    return child.reshape(np.shape(parent_a))


def swap_mutation(perm: np.ndarray, rng) -> np.ndarray:
    """Single-swap mutation: a copy of each row of (n,) or (m, n) with two distinct random
    positions exchanged (n >= 2)."""
    p = np.atleast_2d(np.array(perm, copy=True))
    m, n = p.shape
    if n < 2:
        raise ValueError("swap mutation needs n >= 2")
    i = rng.integers(0, n, m)
    j = (i + rng.integers(1, n, m)) % n  # uniform over the other n - 1 positions
    rows = np.arange(m)
    p[rows, i], p[rows, j] = p[rows, j], p[rows, i]
    return p.reshape(np.shape(perm))


def rank_probabilities(fitness: np.ndarray) -> np.ndarray:
    """Selection probability of each member, proportional to its fitness rank (worst 1, best
    m; ties share the average rank)."""
    ranks = rankdata(np.asarray(fitness, np.float64), method="average")
    return ranks / ranks.sum()


def rank_select(fitness: np.ndarray, n_pairs: int, rng) -> np.ndarray:
    """(n_pairs, 2) indices of parent pairs, each parent drawn with probability proportional to
    its rank; the second parent of a pair is drawn from the others (renormalized), so a pair
    never mates a member with itself. Needs at least two members."""
    p = rank_probabilities(fitness)
    m = len(p)
    if m < 2:
        raise ValueError("rank selection needs at least two members")
    u = rng.random((n_pairs, 2))
    first = np.minimum(np.searchsorted(np.cumsum(p), u[:, 0] * p.sum(), side="right"), m - 1)
    w = np.tile(p, (n_pairs, 1))
    w[np.arange(n_pairs), first] = 0.0
    cdf = np.cumsum(w, axis=1)
    second = np.minimum((cdf <= (u[:, 1] * cdf[:, -1])[:, None]).sum(axis=1), m - 1)
    # Every rank weight is positive, so only rounding at the top end (u close to 1 with the last
    # member drawn first) can land on the first parent; take the member below it instead.
    second = np.where(second == first, m - 2, second)
    return np.stack([first, second], axis=1)


def elites(population: np.ndarray, fitness: np.ndarray, count: int) -> np.ndarray:
    """(count, n) copies of the ``count`` fittest members, best first (ties: lower index)."""
    order = np.argsort(-np.asarray(fitness, np.float64), kind="stable")
    return np.array(population[order[:count]], copy=True)


def initial_population(n: int, size: int, rng, as_given: bool = False) -> np.ndarray:
    """(size, n) random permutations, distinct while n! allows (then repeated, cyclically).

    ``as_given``: the identity (drone i carries packet i) is the first member.
    """
    distinct = min(size, math.factorial(n))
    seen: dict[tuple, None] = {}
    if as_given:
        seen[tuple(range(n))] = None
    while len(seen) < distinct:
        for p in np.argsort(rng.random((2 * size, n)), axis=1):
            seen.setdefault(tuple(p.tolist()), None)
            if len(seen) == distinct:
                break
    perms = np.array(list(seen), np.int64).reshape(-1, n)
    return perms[np.arange(size) % len(perms)]


# ------------------------------------------------------------------------------ GA
@dataclass(frozen=True)
class GAConfig:
    """Settings of the packet-distribution GA (paper 5.5; those it leaves open are ours)."""

    population: int = 20
    """Chromosomes per generation (the paper's 20)."""
    generations: int = 30
    """Most generations after the initial one."""
    patience: int = 10
    """Stop when the best fitness has not improved for this many generations."""
    elite: int = 2
    """Fittest members copied unchanged into the next generation."""
    mutation_rate: float = 0.2
    """Probability that a child gets a single-swap mutation (0.2: no worse than 0.5 or 0.9 on
    12 ten-drone 10x10 scenarios with the exact policy, benchmarks/assignment_timing.py;
    differences within noise)."""
    rollouts: int = 8
    """K: rollouts (common noise streams) per fitness evaluation."""
    seed: int = 0
    """Seeds the initial population, the operators and the rollout noise."""
    seed_as_given: bool = False
    """Put the as-given assignment into the initial population (the paper's is all random)."""

    def __post_init__(self):
        for name, low in (("population", 2), ("generations", 0), ("patience", 1), ("rollouts", 1)):
            check_int(name, getattr(self, name), low)
        check_int("elite", self.elite, 0)
        check_int("seed", self.seed, 0)
        if self.elite >= self.population:
            raise ValueError(
                f"population must be greater than elite (the members copied unchanged), so that "
                f"each generation has room for children: got population={self.population}, "
                f"elite={self.elite}"
            )
        check_float("mutation_rate", self.mutation_rate, 0.0, 1.0)
        check_bool("seed_as_given", self.seed_as_given)


@dataclass
class GAResult:
    """Outcome of ``evolve``."""

    perm: np.ndarray
    """(n,) best assignment found: drone i carries packet ``perm[i]``."""
    fitness: float
    """Its fitness (mean return over the K common noise streams; optimistic, see module doc)."""
    history: np.ndarray
    """(generations run + 1,) best fitness so far after each generation (0: initial)."""
    mean_history: np.ndarray
    """(generations run + 1,) mean fitness of each generation's population."""
    n_evaluations: int
    """Distinct assignments simulated (cache misses)."""
    n_rollouts: int
    """Episodes simulated: n_evaluations x K."""
    wall_s: float
    """Wall time of ``evolve``."""
    cache: dict[tuple[int, ...], float] = field(repr=False)
    """Fitness of every assignment evaluated, keyed by the permutation tuple."""


def search(n: int, fitness, config: GAConfig, rng: np.random.Generator):
    """The GA's generations over permutations of ``n``: ``fitness(population (P, n)) -> (P,)``.

    Generation 0 is a random population; each next one keeps ``elite`` members and fills up with
    children of rank-selected pairs (OX1, then a swap with probability ``mutation_rate``), until
    ``generations`` or ``patience`` generations without a better best. Returns the best
    permutation, its fitness, and the best and mean fitness after each generation. ``evolve``
    (rollout fitness) and ``evolve_on_values`` (a noise-free one) share it.
    """
    cfg = config
    pop = initial_population(n, cfg.population, rng, as_given=cfg.seed_as_given)
    fit = fitness(pop)
    best_i = int(np.argmax(fit))
    best_perm, best_fit = pop[best_i].copy(), float(fit[best_i])
    history, mean_history, stale = [best_fit], [float(fit.mean())], 0
    # One drone has a single assignment: nothing to evolve (and no two genes to swap).
    for _ in range(cfg.generations if n > 1 else 0):
        pairs = rank_select(fit, cfg.population - cfg.elite, rng)
        children = order_one_crossover(pop[pairs[:, 0]], pop[pairs[:, 1]], rng)
        mutate = rng.random(len(children)) < cfg.mutation_rate
        children[mutate] = swap_mutation(children[mutate], rng)
        pop = np.concatenate([elites(pop, fit, cfg.elite), children])
        fit = fitness(pop)
        i = int(np.argmax(fit))
        if fit[i] > best_fit:
            best_perm, best_fit, stale = pop[i].copy(), float(fit[i]), 0
        else:
            stale += 1
        history.append(best_fit)
        mean_history.append(float(fit.mean()))
        if stale >= cfg.patience:
            break
    return best_perm, best_fit, np.array(history), np.array(mean_history)


def evolve(
    scenario: Scenario,
    policy,
    config: GAConfig | None = None,
    env_config: DeliveryConfig | None = None,
) -> GAResult:
    """Search the assignment of packets to drones with the GA (see the module docstring and
    ``search``); the fitness of a permutation is its mean return over the common rollouts."""
    t0 = time.perf_counter()
    cfg = config if config is not None else GAConfig()
    env_cfg = scenario_config(
        env_config if env_config is not None else DeliveryConfig(),
        scenario.n,
        scenario.shared_cells,
    )
    n = scenario.n
    rng = np.random.default_rng([cfg.seed, 0])
    noise = common_noise(env_cfg, cfg.rollouts, n, _noise_seed(cfg.seed))
    cache: dict[tuple[int, ...], float] = {}

    def evaluate(pop: np.ndarray) -> np.ndarray:
        keys = [tuple(p) for p in pop.tolist()]
        new = list(dict.fromkeys(k for k in keys if k not in cache))
        if new:
            values = simulate(scenario, np.array(new), policy, env_cfg, noise).mean(axis=1)
            cache.update(zip(new, values.tolist(), strict=True))
        return np.array([cache[k] for k in keys])

    best_perm, best_fit, history, mean_history = search(n, evaluate, cfg, rng)
    return GAResult(
        perm=best_perm,
        fitness=best_fit,
        history=history,
        mean_history=mean_history,
        n_evaluations=len(cache),
        n_rollouts=len(cache) * cfg.rollouts,
        wall_s=time.perf_counter() - t0,
        cache=cache,
    )


def evolve_on_values(values: np.ndarray, config: GAConfig | None = None) -> GAResult:
    """The GA of ``evolve`` (same operators, selection, elitism, stopping rule and random
    streams) with a noise-free fitness: a permutation's fitness is ``sum_i values[i, perm[i]]``,
    e.g. each drone's exact expected return under the policy
    (``assign.values.policy_value_matrix``). ``n_rollouts`` is 0 and ``cache`` empty: nothing
    is simulated."""
    t0 = time.perf_counter()
    cfg = config if config is not None else GAConfig()
    values = np.asarray(values, np.float64)
    if values.ndim != 2 or values.shape[0] != values.shape[1]:
        raise ValueError(f"values must be an (n, n) matrix, got shape {values.shape}")
    n = values.shape[0]
    rows = np.arange(n)
    rng = np.random.default_rng([cfg.seed, 0])

    evaluations = [0]

    def fitness(pop: np.ndarray) -> np.ndarray:
        evaluations[0] += len(pop)
        return values[rows[None, :], pop].sum(axis=1)

    best_perm, best_fit, history, mean_history = search(n, fitness, cfg, rng)
    return GAResult(
        perm=best_perm,
        fitness=best_fit,
        history=history,
        mean_history=mean_history,
        n_evaluations=evaluations[0],
        n_rollouts=0,
        wall_s=time.perf_counter() - t0,
        cache={},
    )
