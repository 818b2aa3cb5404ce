"""The verdict rules of STUDY.md's claims, one pure function per claim.

Each ``cN_verdict`` takes the plain numbers its notebook has at hand (keyword arguments only),
checks them, and returns a ``Verdict``: the verdict (one of ``results.VERDICTS``), the note
written beside it, and the ``ours`` / ``ci95`` / ``optimum`` that ``StudyRun.claim`` records. The
notes are the notebooks' own words, so a notebook that calls these records the same claims as
before (but for the one-sample sentence below).

The rules, one line each ("interval" is a 95% t-interval of the mean unless said otherwise):

- C1 (02): reproduced when every seed of both networks reaches 95% of the optimum and the small
  network is later: the difference of mean env steps to 95% (small minus large, a seed that never
  gets there counted as the budget) has its 95% Welch interval above 0; partly when at least one
  seed of each reaches it; not reproduced when a network has no seed that does.
- C2 (02): the paper's best configuration ranked by mean final MSE: rank 1 reproduced, ranks 2-6
  partly, lower not reproduced.
- C3 (03): ``trend_verdict`` (which ``study.per`` uses as well) on the Bellman updates to 95% of V*
  by alpha, runs that never get there counted as the budget: a slope below 0 beyond its interval
  and alpha 1's interval below alpha 0's is reproduced; one of them, or any alpha's interval
  below alpha 0's, partly; neither, not reproduced.
- C4 (04): every drone count 1-4 at >= 0.9 of the exact joint optimum (final greedy policy)
  reproduced; one of them at 0.9, or all at >= 0.75, partly; else not reproduced.
- C6 (04): joint DQN+PER's interval below 0.5 of the optimum and deep correction at >= 0.9 by
  2e6 Bellman updates reproduced; joint DQN below 0.5 and the correction's interval above the
  joint DQN's, without a significant loss against the decomposition, partly; else not.
- C7 (04): deep correction at >= 0.9 of the optimum by 3.5e7 Bellman updates (or earlier)
  reproduced; its paired gain over the decomposition above 0 partly; else not reproduced.
- C5 (03): exact value of the greedy policy / exact optimum >= 0.9 reproduced; else partly when
  the intervals of its exact value and of its rollout return both lie above the random policy's;
  else not reproduced.
- C8 (05): final return of the curriculum above plain DQN's in mean and with separated intervals
  reproduced; above in mean only partly; else not reproduced.
- C9 (06): the GA wins at n drones when its paired per-scenario gains over as-given and over
  random both have intervals above 0; wins at every n reproduced, at some partly, at none not.
- C10 (06): with a positive mean as-given return, the interval of the relative gain contains
  +15% reproduced, lies above 0 partly, else not; with a non-positive one (no relative gain
  exists), the interval of the absolute gain above 0 partly, else not reproduced.
- C11 (06): the upper bound of the interval of GA seconds per 10-drone assignment below the
  paper's 5.74 min reproduced, else not reproduced.
- C12 (06): at t = 14 the GA's mean packets picked within 1 of 10 and delivered within 1 of 8
  reproduced; else mean delivered above 5 partly; else not reproduced.

Edges, decided once for every rule:

- Touching is not separated: "above" and "below" are strict, so an interval whose bound equals
  the other's (or equals 0) separates nothing. Closeness tests are inclusive: C10's interval
  contains +15% when a bound is exactly 0.15, C12's counts may be exactly 1 away, C5's ratio
  may be exactly 0.9.
- Runs that never reach a threshold are None: C1 and C3 count them as the budget (a lower bound
  on their steps).
- One sample (one seed, or for C5 one task, for C9-C12 one scenario) gives no interval: the
  rule is applied to the point values, the verdict is capped at "partly", and the note says so
  (``one_sample_note``). Notebook 02's smoke grid search (one seed per configuration) is such a
  case: its C2 note gains that sentence.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from dronelib.common.checks import check_int
from dronelib.common.stats import mean_ci95, welch_difference
from dronelib.study.results import CLAIM_IDS, VERDICTS

PAPER_C2_BEST = {"batch": 32, "buffer": 128, "hidden": 64, "epochs": 16}
"""The paper's best grid-search configuration (Table 2)."""
C2_PARTLY_RANK = 6
"""C2: the paper's configuration within this rank is "partly"."""
C5_RATIO = 0.9
"""C5: exact ratio to the optimum from which the single drone counts as converged."""
C4_RATIO, C4_PARTLY_RATIO = 0.9, 0.75
"""C4: the fraction of the exact joint optimum from which a drone count counts as learned (the
same bar as C5's convergence), and the one every drone count reaching makes it partly."""
C6_FAIL_RATIO = 0.5
"""C6: the joint DQN fails when its interval lies below this fraction of the optimum."""
PAPER_C7_UPDATES = 3.5e7
"""C7: the paper's Bellman updates to convergence with 5 drones."""
PAPER_C10_GAIN = 0.15
"""C10: the paper's relative gain of the GA over as given, 10 drones."""
PAPER_C11_SECONDS = 5.74 * 60
"""C11: the paper's wall time of one 10-drone GA assignment (5.74 min)."""
PAPER_C12_PICKED, PAPER_C12_DELIVERED, C12_TOLERANCE, C12_PARTLY_DELIVERED = 10, 8, 1, 5
"""C12: the paper's packets picked and delivered by t = 14 (of 10), how far ours may be from
them, and the mean delivered above which the claim holds partly."""


@dataclass(frozen=True)
class Verdict:
    """A claim's verdict with its note, and the numbers ``StudyRun.claim`` records beside it;
    ``details``: what the rule found on the way (e.g. C1's ``later``, C9's ``wins``)."""

    verdict: str
    note: str
    ours: object = None
    ci95: tuple | None = None
    optimum: float | None = None
    details: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.verdict not in VERDICTS:
            raise ValueError(f"verdict must be one of {list(VERDICTS)}, got {self.verdict!r}")
        if not isinstance(self.note, str):
            raise ValueError(f"note must be a str, got {type(self.note).__name__}")
        if self.ci95 is not None:
            if len(self.ci95) != 2:
                raise ValueError(f"ci95 must be (lo, hi) or None, got {self.ci95!r}")
            object.__setattr__(self, "ci95", tuple(self.ci95))


CLAIMS = {
    "C1": (
        "a DQN with 56% and one with 15% of the tabular parameter count both learn the 5x5 "
        "rendezvous; the smaller one later",
        "Fig. 8",
    ),
    "C2": (
        "grid search of 36 configs (batch 16/32, buffer 128/512/4096, hidden 16/32/64, "
        "epochs 1/16); best: batch 32, buffer 128, hidden 64, epochs 16",
        "Table 2, Fig. 9",
    ),
    "C3": ("PER converges faster as alpha goes from 0 to 1", "Fig. 10"),
    "C4": ("deep correction learns 5x5 delivery for 1-4 agents", "Fig. 11"),
    "C5": (
        "single agent 10x10 with DQN+PER converges, after 1.2e9 Bellman updates",
        "Fig. 12a",
    ),
    "C6": (
        "10x10, 3 agents: DQN+PER fails; deep correction converges in < 2e6 Bellman updates",
        "Fig. 12b",
    ),
    "C7": ("10x10, 5 agents: deep correction converges at about 3.5e7 Bellman updates", "Fig. 12b"),
    "C8": ("curriculum learning beats plain DQN", "Fig. 13"),
    "C9": (
        "GA packet distribution beats as-given and random assignment for 2, 3 and 4 agents",
        "Figs. 14, 15",
    ),
    "C10": ("10 agents: GA improves the return by about 15%", "Fig. 16"),
    "C11": ("GA assignment for 10 agents takes 5.74 min; inference takes milliseconds", "Fig. 17"),
    "C12": ("10 agents on 10x10 at t = 14: all packets picked, 8 of 10 delivered", "Fig. 18"),
}
"""STUDY.md's claims, id -> (the paper's claim, where the paper shows it): the text the README's
table gives beside each rule's verdict."""
assert tuple(CLAIMS) == CLAIM_IDS


def trend_verdict(summary: dict, counter: str, budget: float) -> dict:
    """The C3 rule: does the number of steps to the threshold fall as alpha goes 0 -> 1?

    Runs that never reach the threshold count as ``budget`` (a lower bound on their true
    steps). Two tests on the per-seed steps of ``summary[alpha][counter]`` (``summary`` as
    ``dronelib.study.curves.summarize_steps`` gives it):

    - slope: the least-squares slope of steps against alpha, with its 95% t-interval;
    - ends: the 95% interval of alpha = 1 lies entirely below that of alpha = 0 (the last and
      first keys of ``summary``).

    ``reproduced`` when both hold (slope < 0 beyond its interval, and the ends separated);
    ``partly`` when one of them holds, or when some alpha > 0 is separated below alpha = 0;
    ``not reproduced`` otherwise. Returns the verdict and the numbers behind it.
    """
    alphas = list(summary)
    filled = {
        a: [budget if v is None else float(v) for v in summary[a][counter]["values"]]
        for a in alphas
    }
    xs = np.concatenate([[float(a)] * len(filled[a]) for a in alphas])
    ys = np.concatenate([filled[a] for a in alphas])
    if np.ptp(ys) == 0:  # every run the same (e.g. none reached): no trend, no spread
        slope, slope_ci = 0.0, [0.0, 0.0]
    else:
        fit = stats.linregress(xs, ys)
        half = stats.t.ppf(0.975, len(xs) - 2) * fit.stderr
        slope, slope_ci = float(fit.slope), [fit.slope - half, fit.slope + half]
    ci = {a: mean_ci95(filled[a]) for a in alphas}  # (mean, lo, hi), censored as the budget
    first, last = alphas[0], alphas[-1]
    ends = ci[last][2] < ci[first][1]
    slope_down = slope_ci[1] < 0
    some_faster = [a for a in alphas[1:] if ci[a][2] < ci[first][1]]
    if slope_down and ends:
        verdict = "reproduced"
    elif slope_down or ends or some_faster:
        verdict = "partly"
    else:
        verdict = "not reproduced"
    return {
        "verdict": verdict,
        "slope": slope,
        "slope_ci95": slope_ci,
        "ends_separated": bool(ends),
        "faster_than_uniform": some_faster,
        "mean_censored": {a: ci[a][0] for a in alphas},
        "ci95_censored": {a: [ci[a][1], ci[a][2]] for a in alphas},
        "ratio_last_first": ci[last][0] / ci[first][0],
    }


# ------------------------------------------------------------------------ boundary checks
def _real(name: str, value) -> float:
    """A finite real number (numpy scalars too; bools refused) as a float."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def _pair(name: str, value) -> tuple[float, float]:
    """``(lo, hi)`` of finite numbers, in no required order (a pass-through to ``ci95``)."""
    if isinstance(value, str | bytes) or not isinstance(value, Sequence) or len(value) != 2:
        raise ValueError(f"{name} must be a pair (lo, hi), got {value!r}")
    return _real(f"{name}[0]", value[0]), _real(f"{name}[1]", value[1])


def _bounds(name: str, value) -> tuple[float, float]:
    """An interval ``(lo, hi)`` with ``lo <= hi``."""
    lo, hi = _pair(name, value)
    if lo > hi:
        raise ValueError(f"{name} must have lo <= hi, got {value!r}")
    return lo, hi


def _mean_interval(name: str, value) -> tuple[float, float, float]:
    """``(mean, lo, hi)`` as ``common.stats.mean_ci95`` returns it: ``lo <= mean <= hi``."""
    if isinstance(value, str | bytes) or not isinstance(value, Sequence) or len(value) != 3:
        raise ValueError(f"{name} must be (mean, lo, hi), got {value!r}")
    mean, lo, hi = (_real(f"{name}[{i}]", v) for i, v in enumerate(value))
    if not lo <= mean <= hi:
        raise ValueError(f"{name} must have lo <= mean <= hi, got {value!r}")
    return mean, lo, hi


def _steps(name: str, values) -> list[float | None]:
    """Per-seed steps to a threshold: non-negative numbers, None where a run never got there."""
    if isinstance(values, str | bytes) or not isinstance(values, Sequence) or len(values) == 0:
        raise ValueError(f"{name} must be a non-empty list of numbers or None, got {values!r}")
    out = []
    for i, v in enumerate(values):
        if v is None:
            out.append(None)
            continue
        v = _real(f"{name}[{i}]", v)
        if v < 0:
            raise ValueError(f"{name}[{i}] must be >= 0 (or None), got {v!r}")
        out.append(v)
    return out


def one_sample_note(verdict: str, note: str, n: int, unit: str) -> tuple[str, str]:
    """With ``n == 1`` (one seed, task or scenario) there is no interval: cap the verdict at
    "partly" and say so at the end of the note. Otherwise both unchanged."""
    if n != 1:
        return verdict, note
    capped = "partly" if verdict == "reproduced" else verdict
    return capped, f"{note}; one {unit}: no 95% interval, so the verdict is at most partly"


def _by_rule(reproduced: bool, partly: bool) -> str:
    return "reproduced" if reproduced else "partly" if partly else "not reproduced"


# -------------------------------------------------------------------------- 02: C1, C2
def c1_verdict(
    *, large_steps, small_steps, budget, small_final, optimum, large_share, small_share
) -> Verdict:
    """C1: both networks learn the 5x5 rendezvous; the smaller one later.

    ``large_steps`` / ``small_steps``: per seed, env steps to 95% of the optimum (None where a
    seed never got there), the same seeds for both; ``budget``: the env steps of a run (what an
    unreached seed counts as); ``small_final``: (mean, lo, hi) of the small network's final
    greedy return (``ours``); ``optimum``: the exact optimum (mean V*); ``large_share`` /
    ``small_share``: parameters as a fraction of the tabular count. ``details``: ``later``
    (None when a network never learns) and ``later_by`` (mean, lo, hi) of the difference.
    """
    large = _steps("large_steps", large_steps)
    small = _steps("small_steps", small_steps)
    if len(large) != len(small):
        raise ValueError(
            f"large_steps and small_steps must have one entry per seed each, got "
            f"{len(large)} and {len(small)}"
        )
    budget = _real("budget", budget)
    if any(v > budget for v in large + small if v is not None):
        raise ValueError(f"steps to 95% must be <= budget ({budget:g})")
    final = _mean_interval("small_final", small_final)
    optimum = _real("optimum", optimum)
    shares = [
        _real(name, v) for name, v in (("large_share", large_share), ("small_share", small_share))
    ]
    for name, share in zip(("large_share", "small_share"), shares, strict=True):
        if share <= 0:
            raise ValueError(f"{name} must be > 0, got {share!r}")
    n = len(large)
    n_large = sum(v is not None for v in large)
    n_small = sum(v is not None for v in small)
    both_learn = n_large == n and n_small == n
    later_by = welch_difference(
        [budget if v is None else v for v in small], [budget if v is None else v for v in large]
    )
    if n_large and n_small:
        later = bool(later_by[1] > 0) if n > 1 else bool(later_by[0] > 0)
        verdict = _by_rule(both_learn and later, True)
    else:
        later, verdict = None, "not reproduced"
    large_pct, small_pct = (f"{share:.0%}" for share in shares)
    note = (
        f"final greedy return of the {small_pct} network; 95% of the optimum reached by "
        f"{n_large}/{n} ({large_pct}) and {n_small}/{n} ({small_pct}) seeds; smaller later: "
        f"{later} (env steps to 95%, small minus large, not reached = budget: "
        f"{later_by[0]:+,.0f} [{later_by[1]:+,.0f}, {later_by[2]:+,.0f}])"
    )
    verdict, note = one_sample_note(verdict, note, n, "seed")
    return Verdict(
        verdict, note, final[0], final[1:], optimum, {"later": later, "later_by": later_by}
    )


def c2_verdict(*, paper_rank, n_configs, best, paper_mse_ci95, n_seeds) -> Verdict:
    """C2: the paper's best of the 36-configuration grid search is ours too.

    ``paper_rank``: 1-based rank of the paper's configuration by mean final MSE among
    ``n_configs``; ``best``: our rank-1 row (``batch``, ``buffer``, ``hidden``, ``epochs``);
    ``paper_mse_ci95``: the MSE interval of the paper's configuration (``ci95``); ``n_seeds``:
    seeds per configuration.
    """
    n_configs = check_int("n_configs", n_configs, 1)
    paper_rank = check_int("paper_rank", paper_rank, 1)
    if paper_rank > n_configs:
        raise ValueError(f"paper_rank must be <= n_configs = {n_configs}, got {paper_rank}")
    if not isinstance(best, Mapping) or any(key not in best for key in PAPER_C2_BEST):
        raise ValueError(f"best must be a mapping with keys {list(PAPER_C2_BEST)}, got {best!r}")
    ci95 = _bounds("paper_mse_ci95", paper_mse_ci95)
    n_seeds = check_int("n_seeds", n_seeds, 1)
    verdict = _by_rule(paper_rank == 1, paper_rank <= C2_PARTLY_RANK)
    ours = (
        f"best: batch {best['batch']}, buffer {best['buffer']}, hidden {best['hidden']}, "
        f"epochs {best['epochs']}; paper's best ranks {paper_rank}/{n_configs}"
    )
    note = (
        f"rule: rank 1 reproduced, top {C2_PARTLY_RANK} partly; ci95 is the MSE interval of the "
        "paper's config"
    )
    verdict, note = one_sample_note(verdict, note, n_seeds, "seed per config")
    return Verdict(verdict, note, ours, ci95, 0.0)


# -------------------------------------------------------------------------- 03: C3, C5
def c3_verdict(*, steps_by_alpha, budget) -> Verdict:
    """C3: prioritized replay converges faster as alpha goes from 0 to 1.

    ``steps_by_alpha``: {alpha: per-seed Bellman updates to 95% of V*, None where a run never
    got there}, alphas increasing, the same number of seeds each; ``budget``: the Bellman
    updates of a whole run, counted for the runs that never got there. ``ours`` is the slope of
    steps against alpha over the mean steps at the first alpha, with its interval.
    """
    if not isinstance(steps_by_alpha, Mapping) or len(steps_by_alpha) < 2:
        raise ValueError(
            f"steps_by_alpha must map at least two alphas to per-seed steps, got {steps_by_alpha!r}"
        )
    alphas = [_real(f"steps_by_alpha key {a!r}", a) for a in steps_by_alpha]
    if any(b <= a for a, b in zip(alphas, alphas[1:], strict=False)):
        raise ValueError(f"steps_by_alpha's alphas must increase, got {list(steps_by_alpha)}")
    budget = check_int("budget", budget, 1)
    values = {a: _steps(f"steps_by_alpha[{a!r}]", v) for a, v in steps_by_alpha.items()}
    n_seeds = {len(v) for v in values.values()}
    if len(n_seeds) != 1:
        raise ValueError(f"steps_by_alpha must hold as many seeds for every alpha, got {n_seeds}")
    (n,) = n_seeds
    for a, vals in values.items():
        over = [v for v in vals if v is not None and v > budget]
        if over:
            raise ValueError(f"steps_by_alpha[{a!r}] has steps {over} above budget {budget}")
    first, last = list(steps_by_alpha)[0], list(steps_by_alpha)[-1]
    if all(v == 0 for v in values[first]):
        raise ValueError(
            f"steps_by_alpha[{first!r}] is all 0: no slope relative to the first alpha exists"
        )
    trend = trend_verdict(
        {a: {"steps": {"values": v}} for a, v in values.items()}, "steps", budget=budget
    )
    base = trend["mean_censored"][first]
    rel = trend["slope"] / base
    rel_ci = tuple(c / base for c in trend["slope_ci95"])
    reached = {a: sum(v is not None for v in values[a]) for a in (first, last)}
    a0, a1 = f"{alphas[0]:g}", f"{alphas[-1]:g}"
    note = (
        f"ours: fractional change of Bellman updates to 95% of V* per unit alpha (least squares "
        f"over {n} seeds x {len(alphas)} alphas, not reached = budget {budget:,}); "
        f"alpha {a0}: {reached[first]}/{n} reached, alpha {a1}: {reached[last]}/{n}; "
        f"alpha {a1} CI below alpha {a0} CI: {trend['ends_separated']}"
    )
    verdict, note = one_sample_note(trend["verdict"], note, n, "seed per alpha")
    return Verdict(verdict, note, rel, rel_ci, None, {"trend": trend})


def c5_verdict(
    *,
    value,
    ratio,
    rollout_return_lo,
    random_return_hi,
    optimum,
    n_tasks,
    success_rate,
    optimal_success_rate,
    bellman_updates,
    train_wall_s,
) -> Verdict:
    """C5: DQN+PER converges on single-drone 10x10 delivery.

    ``value``: (mean, lo, hi) of the greedy policy's exact value over the ``n_tasks`` fixed
    tasks (``ours``); ``ratio``: (ratio, lo, hi) of its mean to the mean exact ``optimum``
    (a bootstrap interval, ``per.ratio_ci95``); ``rollout_return_lo``: lower bound of the
    greedy rollouts' return; ``random_return_hi``: upper bound of the random policy's return;
    the success rates, Bellman updates and training seconds go into the note.
    """
    value = _mean_interval("value", value)
    if isinstance(ratio, str | bytes) or not isinstance(ratio, Sequence) or len(ratio) != 3:
        raise ValueError(f"ratio must be (ratio, lo, hi), got {ratio!r}")
    ratio_mean = _real("ratio[0]", ratio[0])
    ratio_lo, ratio_hi = _bounds("ratio[1:]", ratio[1:])
    rollout_lo = _real("rollout_return_lo", rollout_return_lo)
    random_hi = _real("random_return_hi", random_return_hi)
    optimum = _real("optimum", optimum)
    n_tasks = check_int("n_tasks", n_tasks, 1)
    rates = {}
    for name, rate in (
        ("success_rate", success_rate),
        ("optimal_success_rate", optimal_success_rate),
    ):
        rates[name] = _real(name, rate)
        if not 0.0 <= rates[name] <= 1.0:
            raise ValueError(f"{name} must be in [0, 1], got {rate!r}")
    updates = _real("bellman_updates", bellman_updates)
    wall = _real("train_wall_s", train_wall_s)
    if updates < 0 or wall < 0:
        raise ValueError(f"bellman_updates and train_wall_s must be >= 0, got {updates}, {wall}")
    learned = value[1] > random_hi and rollout_lo > random_hi
    verdict = _by_rule(ratio_mean >= C5_RATIO, learned)
    note = (
        f"exact mean value of the greedy policy over {n_tasks} fixed tasks; ratio to optimum "
        f"{ratio_mean:.3f} [{ratio_lo:.3f}, {ratio_hi:.3f}] (rule: >= {C5_RATIO:g} reproduced); "
        f"success {rates['success_rate']:.3f} vs optimal {rates['optimal_success_rate']:.3f}; "
        f"{updates:.3g} Bellman updates in {wall:.0f} s of training"
    )
    verdict, note = one_sample_note(verdict, note, n_tasks, "task")
    return Verdict(verdict, note, value[0], value[1:], optimum, {"learned": learned})


# -------------------------------------------------------------------- 04: C4, C6, C7
def _by_drones(name: str, value, allow_empty: bool = False) -> dict:
    if not isinstance(value, Mapping) or not (value or allow_empty):
        raise ValueError(f"{name} must map drone counts to (mean, lo, hi), got {value!r}")
    return {n: _mean_interval(f"{name}[{n!r}]", v) for n, v in value.items()}


def _fmt(interval) -> str:
    return f"{interval[0]:.3f} [{interval[1]:.3f}, {interval[2]:.3f}]"


def _other_bases_note(other_bases) -> str:
    """``; on other bases: <label>: <ratio> (gain <gain>), ...`` for ``other_bases``, a mapping
    {label: ((mean, lo, hi) ratio, (mean, lo, hi) gain)}; empty for None or {}."""
    if not other_bases:
        return ""
    if not isinstance(other_bases, Mapping):
        raise ValueError(f"other_bases must map labels to (ratio, gain), got {other_bases!r}")
    parts = []
    for label, value in other_bases.items():
        if not isinstance(value, tuple | list) or len(value) != 2:
            raise ValueError(f"other_bases[{label!r}] must be (ratio, gain), got {value!r}")
        ratio = _mean_interval(f"other_bases[{label!r}] ratio", value[0])
        gain = _mean_interval(f"other_bases[{label!r}] gain", value[1])
        parts.append(f"{label}: {_fmt(ratio)} (gain {_fmt(gain)})")
    return "; on other bases: " + "; ".join(parts)


def c4_verdict(
    *, ratios, decomposition, gains, n_seeds, updates, other_bases=None, kept=False
) -> Verdict:
    """C4: deep correction learns 5x5 delivery for 1-4 drones.

    ``ratios``: {drones: (mean, lo, hi)} of the final greedy policy's return as a fraction of
    the exact joint optimum (1 drone: the single-drone DQN, scored exactly; 2-4: the corrected
    joint policy, by rollouts on fixed tasks) over ``n_seeds`` seeds; ``decomposition`` and
    ``gains``: {drones: (mean, lo, hi)} of the decomposition alone and of the paired gain of the
    correction over it (2-4 drones); ``updates``: {drones: Bellman updates of the run}. ``ours``
    is the smallest mean ratio over the drone counts. ``other_bases`` ({label: (ratio, gain)},
    the same runs on other bases) goes into the note only. ``kept``: the 2-4 drone figures are
    each run's kept network (chosen on validation tasks), not its last; the note says so.
    """
    ratios = _by_drones("ratios", ratios)
    decomposition = _by_drones("decomposition", decomposition, allow_empty=True)
    gains = _by_drones("gains", gains, allow_empty=True)
    if not set(decomposition) <= set(ratios) or set(gains) != set(decomposition):
        raise ValueError("decomposition and gains must have the same drone counts, within ratios'")
    n_seeds = check_int("n_seeds", n_seeds, 1)
    means = {n: r[0] for n, r in ratios.items()}
    verdict = _by_rule(
        all(m >= C4_RATIO for m in means.values()),
        any(m >= C4_RATIO for m in means.values())
        or all(m >= C4_PARTLY_RATIO for m in means.values()),
    )
    worst = min(ratios, key=lambda n: ratios[n][0])
    parts = []
    for n, r in ratios.items():
        text = f"{n} drone{'s' if n != 1 else ''}: {_fmt(r)}"
        if n in gains:
            text += f" (decomposition alone {_fmt(decomposition[n])}, gain {_fmt(gains[n])})"
        parts.append(
            text + f" {'in runs of' if kept and n in gains else 'after'} "
            f"{float(updates[n]):.3g} Bellman updates"
        )
    which = "kept network's (chosen on validation tasks)" if kept else "final"
    note = (
        f"{which} greedy return / exact joint optimum, {n_seeds} seeds; "
        + "; ".join(parts)
        + f" (rule: every drone count >= {C4_RATIO:g} reproduced; one of them, or all "
        f">= {C4_PARTLY_RATIO:g}, partly)" + _other_bases_note(other_bases)
    )
    verdict, note = one_sample_note(verdict, note, n_seeds, "seed")
    return Verdict(verdict, note, ratios[worst][0], ratios[worst][1:], 1.0, {"worst": worst})


def _check_optional(name: str, value):
    return None if value is None else _mean_interval(name, value)


def c6_verdict(
    *,
    correction_at_paper,
    correction_final,
    joint_final,
    gain,
    decomposition,
    budget,
    n_seeds,
    other_bases=None,
    kept=False,
) -> Verdict:
    """C6: 10x10 with 3 drones, joint DQN+PER fails and deep correction converges in fewer than
    2e6 Bellman updates.

    Every value is the greedy joint return as a fraction of the exact joint optimum, (mean, lo,
    hi) over ``n_seeds`` seeds: ``correction_at_paper`` at 2e6 Bellman updates (None when the
    budget ended before), ``correction_final`` and ``joint_final`` at the end of the ``budget``
    (Bellman updates), ``gain``: the correction's paired gain over the decomposition alone, whose
    ratio is ``decomposition``. Converged: at least ``C5_RATIO`` of the optimum at 2e6; failed:
    the joint DQN's interval below ``C6_FAIL_RATIO``. ``other_bases`` and ``kept`` (the final
    figures are the kept networks', chosen on validation tasks) as in ``c4_verdict``.
    """
    at_paper = _check_optional("correction_at_paper", correction_at_paper)
    final = _mean_interval("correction_final", correction_final)
    joint = _mean_interval("joint_final", joint_final)
    gain = _mean_interval("gain", gain)
    decomposition = _real("decomposition", decomposition)
    budget = _real("budget", budget)
    n_seeds = check_int("n_seeds", n_seeds, 1)
    fails = joint[2] < C6_FAIL_RATIO
    converged = at_paper is not None and at_paper[0] >= C5_RATIO
    beats = final[1] > joint[2] and gain[2] >= 0
    verdict = _by_rule(fails and converged, fails and beats)
    shown = at_paper if at_paper is not None else final
    end = (
        f"kept network (chosen on validation tasks, runs of {budget:.3g} updates)"
        if kept
        else f"at the end ({budget:.3g} updates)"
    )
    where = (
        "at 2e6 Bellman updates"
        if at_paper is not None
        else (end if kept else f"at the end ({budget:.3g})")
    )
    note = (
        f"deep correction {where}: {_fmt(shown)} of the exact optimum; {end} "
        f"{_fmt(final)}, the decomposition alone {decomposition:.3f}, "
        f"gain {_fmt(gain)}; joint DQN+PER {_fmt(joint)}; {n_seeds} seeds (rule: joint DQN "
        f"below {C6_FAIL_RATIO:g} and the correction >= {C5_RATIO:g} by 2e6 reproduced; joint "
        "DQN below and the correction above it without losing to the decomposition partly)"
        + _other_bases_note(other_bases)
    )
    verdict, note = one_sample_note(verdict, note, n_seeds, "seed")
    details = {"joint_fails": fails, "converged": converged, "beats_joint": beats}
    return Verdict(verdict, note, shown[0], shown[1:], 1.0, details)


def c7_verdict(
    *,
    correction_at_paper,
    correction_final,
    gain,
    decomposition,
    budget,
    n_seeds,
    other_bases=None,
    kept=False,
):
    """C7: 10x10 with 5 drones, deep correction converges at about 3.5e7 Bellman updates.

    As ``c6_verdict``: ``correction_at_paper`` at 3.5e7 updates (None when the ``budget`` ended
    before), ``correction_final`` at the end, ``gain`` over the ``decomposition`` alone.
    Converged (by 3.5e7, or within a shorter budget): at least ``C5_RATIO`` of the optimum.
    ``other_bases`` and ``kept`` as in ``c4_verdict``.
    """
    at_paper = _check_optional("correction_at_paper", correction_at_paper)
    final = _mean_interval("correction_final", correction_final)
    gain = _mean_interval("gain", gain)
    decomposition = _real("decomposition", decomposition)
    budget = _real("budget", budget)
    n_seeds = check_int("n_seeds", n_seeds, 1)
    shown = at_paper if at_paper is not None else final
    converged = shown[0] >= C5_RATIO
    verdict = _by_rule(converged, gain[1] > 0)
    which = (
        f"'s kept network (chosen on validation tasks, runs of {budget:.3g} Bellman updates)"
        if kept
        else f" after {budget:.3g} Bellman updates"
    )
    note = (
        f"deep correction{which}: {_fmt(final)} of the exact optimum, "
        f"the decomposition alone {decomposition:.3f}, gain {_fmt(gain)}; {n_seeds} seeds"
    )
    if at_paper is None:
        note += f"; the budget stops {PAPER_C7_UPDATES / budget:.0f}x short of the paper's 3.5e7"
    note += f" (rule: >= {C5_RATIO:g} reproduced; a gain over the decomposition above 0 partly)"
    note += _other_bases_note(other_bases)
    verdict, note = one_sample_note(verdict, note, n_seeds, "seed")
    return Verdict(verdict, note, shown[0], shown[1:], 1.0, {"converged": converged})


# ------------------------------------------------------------------------------- 05: C8
def c8_verdict(
    *,
    curriculum,
    plain,
    n_seeds,
    curve_mean_curriculum,
    curve_mean_plain,
    optimum,
    eval_tasks,
    env_steps,
) -> Verdict:
    """C8: curriculum learning beats plain DQN.

    ``curriculum`` / ``plain``: (mean, lo, hi) over ``n_seeds`` seeds of the final greedy
    policy's exact value (backward induction, no rollouts) on the ``eval_tasks`` level-3 tasks
    after ``env_steps`` env steps; the curve means (mean rollout return over the whole learning
    curve) and the exact ``optimum`` go into the note.
    """
    cur = _mean_interval("curriculum", curriculum)
    dqn = _mean_interval("plain", plain)
    n_seeds = check_int("n_seeds", n_seeds, 1)
    area_cur = _real("curve_mean_curriculum", curve_mean_curriculum)
    area_dqn = _real("curve_mean_plain", curve_mean_plain)
    optimum = _real("optimum", optimum)
    eval_tasks = check_int("eval_tasks", eval_tasks, 1)
    env_steps = check_int("env_steps", env_steps, 0)
    above = cur[0] > dqn[0]
    verdict = _by_rule(above and cur[1] > dqn[2], above)
    note = (
        f"final greedy policy's exact value on {eval_tasks} level-3 tasks after {env_steps:,} "
        f"env steps, {n_seeds} seeds; plain DQN {dqn[0]:.4f} [{dqn[1]:.4f}, {dqn[2]:.4f}]; "
        f"mean rollout return over the curve {area_cur:.4f} (curriculum) vs {area_dqn:.4f} "
        "(plain DQN)"
    )
    verdict, note = one_sample_note(verdict, note, n_seeds, "seed per method")
    return Verdict(verdict, note, cur[0], cur[1:], optimum)


# ---------------------------------------------------------------------- 06: C9 to C12
def c9_verdict(
    *, gains_vs_as_given, gains_vs_random, ga_fraction, ga_fraction_ci95, n_scenarios, shown=3
) -> Verdict:
    """C9: the GA's assignment beats as-given and random assignment for 2, 3 and 4 drones.

    ``gains_vs_as_given`` / ``gains_vs_random``: {drones: (mean, lo, hi) of the paired
    per-scenario return GA minus the baseline over ``n_scenarios``}, the same drone counts in
    the same order; ``ga_fraction`` / ``ga_fraction_ci95``: the GA's return as a fraction of the
    exact optimum for ``shown`` drones (``ours``).
    """
    for name, gains in (
        ("gains_vs_as_given", gains_vs_as_given),
        ("gains_vs_random", gains_vs_random),
    ):
        if not isinstance(gains, Mapping) or not gains:
            raise ValueError(f"{name} must map drone counts to (mean, lo, hi), got {gains!r}")
    if list(gains_vs_as_given) != list(gains_vs_random):
        raise ValueError(
            f"gains_vs_as_given and gains_vs_random must have the same drone counts, got "
            f"{list(gains_vs_as_given)} and {list(gains_vs_random)}"
        )
    wins = {}
    for n, g_as in gains_vs_as_given.items():
        lo_as = _mean_interval(f"gains_vs_as_given[{n!r}]", g_as)[1]
        lo_rand = _mean_interval(f"gains_vs_random[{n!r}]", gains_vs_random[n])[1]
        wins[n] = lo_as > 0 and lo_rand > 0
    fraction = _real("ga_fraction", ga_fraction)
    ci95 = _pair("ga_fraction_ci95", ga_fraction_ci95)
    n_scenarios = check_int("n_scenarios", n_scenarios, 1)
    shown = check_int("shown", shown, 1)
    verdict = _by_rule(all(wins.values()), any(wins.values()))
    note = (
        f"ours: the GA's expected return as a fraction of the exact optimum, {shown} drones; "
        "significant wins over both baselines by drone count: "
        + ", ".join(f"{n}: {'yes' if w else 'no'}" for n, w in wins.items())
    )
    verdict, note = one_sample_note(verdict, note, n_scenarios, "scenario")
    return Verdict(verdict, note, fraction, ci95, 1.0, {"wins": wins})


def c10_verdict(
    *,
    gain,
    as_given_mean,
    optimum,
    ga_fraction,
    policy_optimal_fraction,
    greedy_nearest_fraction,
    n_scenarios,
) -> Verdict:
    """C10: with 10 drones the GA improves the return over as given by about 15%.

    ``gain``: (mean, lo, hi) of the paired per-scenario return GA minus as given over
    ``n_scenarios``; ``as_given_mean``: the mean as-given return; ``optimum``: the mean exact
    optimal return (``optimum``); the three fractions of the optimum go into the note. ``ours``
    is the relative gain (gain over the as-given mean) when that mean is positive, else the
    absolute gain.
    """
    gain, lo, hi = _mean_interval("gain", gain)
    base = _real("as_given_mean", as_given_mean)
    optimum = _real("optimum", optimum)
    fractions = {
        name: _real(name, v)
        for name, v in (
            ("ga_fraction", ga_fraction),
            ("policy_optimal_fraction", policy_optimal_fraction),
            ("greedy_nearest_fraction", greedy_nearest_fraction),
        )
    }
    n_scenarios = check_int("n_scenarios", n_scenarios, 1)
    if base > 0:
        if optimum == 0:
            raise ValueError("optimum must not be 0: the note gives the gain as a share of it")
        rel, rel_lo, rel_hi = gain / base, lo / base, hi / base
        verdict = _by_rule(rel_lo <= PAPER_C10_GAIN <= rel_hi, rel_lo > 0)
        note_rel = (
            f"relative gain of the GA over as given (mean as-given return {base:.3f}); "
            f"the gain is {gain / optimum:.1%} of the exact optimum's return"
        )
    else:  # a relative gain over a non-positive base is meaningless: the absolute gain
        rel, rel_lo, rel_hi = gain, lo, hi
        verdict = _by_rule(False, lo > 0)
        note_rel = (
            f"absolute gain of the GA over as given: the mean as-given return {base:.3f} "
            "is not positive, so no relative gain exists"
        )
    note = (
        f"{note_rel}; GA at {fractions['ga_fraction']:.1%} of the exact optimum, "
        f"best for this policy {fractions['policy_optimal_fraction']:.1%}, "
        f"greedy nearest {fractions['greedy_nearest_fraction']:.1%}"
    )
    verdict, note = one_sample_note(verdict, note, n_scenarios, "scenario")
    return Verdict(verdict, note, rel, (rel_lo, rel_hi), optimum, {"relative": base > 0})


def c11_verdict(
    *, wall_s, n_scenarios, generations_mean, latency_10_ms, latency_1000_ms
) -> Verdict:
    """C11: a 10-drone GA assignment takes (at most) the paper's 5.74 min.

    ``wall_s``: (mean, lo, hi) of the GA's seconds per 10-drone assignment over ``n_scenarios``
    (``ours``); the mean generations and the latencies of one joint decision for 10 and 1000
    drones (ms) go into the note.
    """
    mean, lo, hi = _mean_interval("wall_s", wall_s)
    n_scenarios = check_int("n_scenarios", n_scenarios, 1)
    generations = _real("generations_mean", generations_mean)
    lat10 = _real("latency_10_ms", latency_10_ms)
    lat1000 = _real("latency_1000_ms", latency_1000_ms)
    if min(mean, generations, lat10, lat1000) < 0:
        raise ValueError("the mean of wall_s, generations_mean and the latencies must be >= 0")
    verdict = _by_rule(hi < PAPER_C11_SECONDS, False)
    note = (
        f"seconds per 10-drone GA assignment on this 2-core CPU, {n_scenarios} scenarios, "
        f"{generations:.1f} generations on average (the paper: {PAPER_C11_SECONDS:.0f} s); one "
        f"joint decision takes {lat10:.2f} ms for 10 drones and {lat1000:.2f} ms for 1000 "
        "(100 episodes of 10, one batch)"
    )
    verdict, note = one_sample_note(verdict, note, n_scenarios, "scenario")
    return Verdict(verdict, note, mean, (lo, hi), None)


def c12_verdict(
    *, picked_mean, delivered, optimum_delivered, optimum_picked, n_scenarios
) -> Verdict:
    """C12: 10 drones on 10x10 at t = 14: all 10 packets picked, 8 delivered.

    ``picked_mean``: the GA assignment's mean packets picked by t = 14 over ``n_scenarios``;
    ``delivered``: (mean, lo, hi) of its packets delivered by then (``ours``);
    ``optimum_delivered`` / ``optimum_picked``: the same means for the exact assignment flown
    by the exact policy (``optimum`` is the delivered one).
    """
    picked = _real("picked_mean", picked_mean)
    d_mean, d_lo, d_hi = _mean_interval("delivered", delivered)
    opt_delivered = _real("optimum_delivered", optimum_delivered)
    opt_picked = _real("optimum_picked", optimum_picked)
    n_scenarios = check_int("n_scenarios", n_scenarios, 1)
    close = (
        abs(picked - PAPER_C12_PICKED) <= C12_TOLERANCE
        and abs(d_mean - PAPER_C12_DELIVERED) <= C12_TOLERANCE
    )
    verdict = _by_rule(close, d_mean > C12_PARTLY_DELIVERED)
    note = (
        f"mean packets delivered at t = 14 with the GA's assignment over {n_scenarios} "
        f"scenarios; mean picked {picked:.2f}; the exact optimum (exact assignment, exact "
        f"policy) delivers {opt_delivered:.2f} and picks {opt_picked:.2f} by then"
    )
    verdict, note = one_sample_note(verdict, note, n_scenarios, "scenario")
    return Verdict(verdict, note, d_mean, (d_lo, d_hi), opt_delivered)
