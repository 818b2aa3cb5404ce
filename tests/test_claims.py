"""The claim rules of ``dronelib.study.claims``: every branch of every rule, the edges (intervals
that touch, runs that never reach the threshold, one seed or scenario), the boundary checks, and
agreement with the verdicts and notes of saved results files."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest

from dronelib.common.stats import mean_ci95
from dronelib.solve.fuel_aware import STRANDED
from dronelib.study import claims, per, scaling, tuning
from dronelib.study.claims import Verdict
from dronelib.study.correction import corrected_ratio_at, other_bases, triple
from dronelib.study.rendezvous import HAND_SET_02
from dronelib.study.results import VERDICTS
from dronelib.study.tuning import trial_label

ONE_SEED = "; one seed: no 95% interval, so the verdict is at most partly"
ONE_SCENARIO = "; one scenario: no 95% interval, so the verdict is at most partly"


# ---------------------------------------------------------------------------- Verdict
def test_verdict_checks_its_fields_and_is_frozen():
    v = Verdict("partly", "why", ours=1.0, ci95=[0.5, 1.5], optimum=2.0)
    assert v.ci95 == (0.5, 1.5)
    with pytest.raises(dataclasses.FrozenInstanceError):
        v.verdict = "reproduced"
    with pytest.raises(ValueError, match="verdict must be one of"):
        Verdict("mostly", "why")
    with pytest.raises(ValueError, match="ci95 must be"):
        Verdict("partly", "why", ci95=(1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="note must be a str"):
        Verdict("partly", None)


def test_one_sample_caps_at_partly_and_says_so():
    assert claims.one_sample_note("reproduced", "n", 2, "seed") == ("reproduced", "n")
    assert claims.one_sample_note("reproduced", "n", 1, "seed") == ("partly", "n" + ONE_SEED)
    for verdict in ("partly", "not reproduced"):
        assert claims.one_sample_note(verdict, "n", 1, "seed")[0] == verdict


def test_rules_take_keyword_arguments_only():
    with pytest.raises(TypeError):
        claims.c11_verdict((1.0, 0.5, 1.5), 10, 3.0, 0.1, 1.0)


# --------------------------------------------------------------------------------- C1
SHARES = dict(large_share=0.579136, small_share=0.1488)


def c1(large, small, final=(0.5, 0.4, 0.6), budget=1000):
    return claims.c1_verdict(
        large_steps=large,
        small_steps=small,
        budget=budget,
        small_final=final,
        optimum=0.62,
        **SHARES,
    )


def test_c1_reproduced_when_every_seed_learns_and_the_small_one_later():
    v = c1([100, 200, 150], [300, 400, 350])
    assert v.verdict == "reproduced"
    assert v.note == (
        "final greedy return of the 15% network; 95% of the optimum reached by 3/3 (58%) and "
        "3/3 (15%) seeds; smaller later: True (env steps to 95%, small minus large, not reached "
        "= budget: +200 [+87, +313])"
    )
    assert (v.ours, v.ci95, v.optimum) == (0.5, (0.4, 0.6), 0.62)
    assert v.details["later_by"] == pytest.approx((200, 86.7, 313.3), abs=0.1)


def test_c1_later_needs_the_interval_above_zero():
    v = c1([100, 200, 300], [150, 250, 350])  # later in mean, within the noise
    assert v.verdict == "partly" and v.details["later"] is False
    v = c1([300, 400], [100, 200])  # both learn, the small one earlier
    assert v.verdict == "partly" and "smaller later: False" in v.note


def test_c1_partly_and_not_reproduced():
    v = c1([100, None], [300, 400])  # one large seed never gets there
    assert v.verdict == "partly" and "reached by 1/2 (58%) and 2/2 (15%)" in v.note
    v = c1([None, None], [300, 400])  # the large network never learns
    assert v.verdict == "not reproduced" and "smaller later: None" in v.note
    assert c1([100, 200], [None, None]).verdict == "not reproduced"


def test_c1_counts_unreached_seeds_as_the_budget():
    v = c1([100, 100, 100], [100, None, None], budget=1000)
    assert v.details["later_by"][0] == pytest.approx(600)


def test_c1_one_seed():
    v = c1([100], [300], final=(0.5, 0.5, 0.5))
    assert v.verdict == "partly" and "smaller later: True" in v.note and v.note.endswith(ONE_SEED)
    assert c1([None], [300]).verdict == "not reproduced"


def test_c1_checks_its_inputs():
    with pytest.raises(ValueError, match="one entry per seed"):
        c1([100, 200], [300])
    with pytest.raises(ValueError, match="large_steps must be a non-empty list"):
        c1([], [])
    with pytest.raises(ValueError, match=r"small_steps\[1\] must be >= 0"):
        c1([100, 200], [300, -1])
    with pytest.raises(ValueError, match=r"large_steps\[0\] must be a finite number"):
        c1([True, 200], [300, 400])
    with pytest.raises(ValueError, match="must be <= budget"):
        c1([100, 2000], [300, 400])
    with pytest.raises(ValueError, match="small_final must have lo <= mean <= hi"):
        c1([100], [200], final=(0.5, 0.6, 0.7))
    with pytest.raises(ValueError, match="small_share must be > 0"):
        claims.c1_verdict(
            large_steps=[1],
            small_steps=[2],
            budget=10,
            small_final=(0, 0, 0),
            optimum=1,
            large_share=0.5,
            small_share=0,
        )


# --------------------------------------------------------------------------------- C2
BEST = dict(batch=16, buffer=512, hidden=64, epochs=16)


def c2(rank, n_seeds=3, n_configs=36):
    return claims.c2_verdict(
        paper_rank=rank, n_configs=n_configs, best=BEST, paper_mse_ci95=[0.1, 0.3], n_seeds=n_seeds
    )


def test_c2_rank_rule():
    assert [c2(r).verdict for r in (1, 2, 6, 7, 36)] == [
        "reproduced",
        "partly",
        "partly",
        "not reproduced",
        "not reproduced",
    ]
    v = c2(11)
    assert v.ours == "best: batch 16, buffer 512, hidden 64, epochs 16; paper's best ranks 11/36"
    assert v.note == (
        "rule: rank 1 reproduced, top 6 partly; ci95 is the MSE interval of the paper's config"
    )
    assert (v.ci95, v.optimum) == ((0.1, 0.3), 0.0)


def test_c2_one_seed_per_config():
    v = c2(1, n_seeds=1)
    assert v.verdict == "partly"
    assert v.note.endswith(
        "paper's config; one seed per config: no 95% interval, so the verdict is at most partly"
    )
    assert c2(11, n_seeds=1).verdict == "not reproduced"


def test_c2_checks_its_inputs():
    with pytest.raises(ValueError, match="paper_rank must be an integer >= 1"):
        c2(0)
    with pytest.raises(ValueError, match="paper_rank must be <= n_configs = 36"):
        c2(37)
    with pytest.raises(ValueError, match="n_seeds must be an integer >= 1"):
        c2(1, n_seeds=0)
    with pytest.raises(ValueError, match="best must be a mapping"):
        claims.c2_verdict(
            paper_rank=1, n_configs=36, best={"batch": 32}, paper_mse_ci95=[0, 1], n_seeds=1
        )
    with pytest.raises(ValueError, match="paper_mse_ci95 must have lo <= hi"):
        claims.c2_verdict(paper_rank=1, n_configs=36, best=BEST, paper_mse_ci95=[1, 0], n_seeds=1)


# --------------------------------------------------------------------------------- C3
ALPHAS = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]


def test_c3_falling_steps_reproduce_and_agree_with_trend_verdict():
    rng = np.random.default_rng(0)
    steps = {a: list(1000 - 500 * a + rng.normal(0, 20, 5)) for a in ALPHAS}
    v = claims.c3_verdict(steps_by_alpha=steps, budget=2000)
    assert v.verdict == "reproduced" and v.ours < 0 and v.ci95[1] < 0 and v.optimum is None
    summary = {a: {"bellman_updates": {"values": s}} for a, s in steps.items()}
    trend = per.trend_verdict(summary, "bellman_updates", budget=2000)
    assert v.verdict == trend["verdict"]
    assert v.ours == trend["slope"] / trend["mean_censored"][0.0]
    assert "over 5 seeds x 6 alphas, not reached = budget 2,000" in v.note
    flat = {a: list(1000 + rng.normal(0, 50, 5)) for a in ALPHAS}
    assert claims.c3_verdict(steps_by_alpha=flat, budget=2000).verdict == "not reproduced"


def test_c3_never_reached_counts_as_the_budget():
    v = claims.c3_verdict(steps_by_alpha={a: [None, None] for a in ALPHAS}, budget=8704)
    assert (v.verdict, v.ours, v.ci95) == ("not reproduced", 0.0, (0.0, 0.0))
    assert v.note == (
        "ours: fractional change of Bellman updates to 95% of V* per unit alpha (least squares "
        "over 2 seeds x 6 alphas, not reached = budget 8,704); alpha 0: 0/2 reached, alpha 1: "
        "0/2; alpha 1 CI below alpha 0 CI: False"
    )
    # alpha 0 never gets there: at the budget, far above alpha 1, so the trend holds.
    v = claims.c3_verdict(steps_by_alpha={0.0: [None] * 3, 1.0: [100, 110, 120]}, budget=5000)
    assert v.verdict == "reproduced" and "alpha 0: 0/3 reached, alpha 1: 3/3" in v.note


def test_c3_touching_intervals_are_not_separated():
    # alpha 1's interval [100, 100] touches alpha 0's: not below it; the middle one is.
    steps = {0.0: [100, 100], 0.5: [10, 10], 1.0: [100, 100]}
    v = claims.c3_verdict(steps_by_alpha=steps, budget=1000)
    assert v.verdict == "partly" and v.note.endswith("alpha 1 CI below alpha 0 CI: False")


def test_c3_one_seed_per_alpha():
    steps = {a: [1000 - 500 * a] for a in ALPHAS}
    summary = {a: {"s": {"values": s}} for a, s in steps.items()}
    assert per.trend_verdict(summary, "s", budget=2000)["verdict"] == "reproduced"
    v = claims.c3_verdict(steps_by_alpha=steps, budget=2000)
    assert v.verdict == "partly"
    assert v.note.endswith(
        "CI: True; one seed per alpha: no 95% interval, so the verdict is at most partly"
    )


def test_c3_names_its_alphas():
    v = claims.c3_verdict(steps_by_alpha={0.2: [5, 6], 0.6: [3, 4]}, budget=10)
    assert "alpha 0.2: 2/2 reached, alpha 0.6: 2/2; alpha 0.6 CI below alpha 0.2 CI" in v.note


def test_c3_checks_its_inputs():
    with pytest.raises(ValueError, match="at least two alphas"):
        claims.c3_verdict(steps_by_alpha={0.0: [1]}, budget=10)
    with pytest.raises(ValueError, match="alphas must increase"):
        claims.c3_verdict(steps_by_alpha={1.0: [1], 0.0: [1]}, budget=10)
    with pytest.raises(ValueError, match="as many seeds for every alpha"):
        claims.c3_verdict(steps_by_alpha={0.0: [1, 2], 1.0: [1]}, budget=10)
    with pytest.raises(ValueError, match="above budget 10"):
        claims.c3_verdict(steps_by_alpha={0.0: [1, 20], 1.0: [1, 2]}, budget=10)
    with pytest.raises(ValueError, match="budget must be an integer >= 1"):
        claims.c3_verdict(steps_by_alpha={0.0: [1], 1.0: [1]}, budget=10.0)
    with pytest.raises(ValueError, match=r"steps_by_alpha\[0.0\] is all 0"):
        claims.c3_verdict(steps_by_alpha={0.0: [0, 0], 1.0: [1, 2]}, budget=10)
    with pytest.raises(ValueError, match=r"steps_by_alpha\[1.0\]\[0\] must be a finite"):
        claims.c3_verdict(steps_by_alpha={0.0: [1], 1.0: ["x"]}, budget=10)


# --------------------------------------------------------------------------------- C5
def c5(ratio=0.5, value=(0.1, 0.05, 0.15), rollout_lo=0.04, random_hi=-0.5, n_tasks=1000, **kw):
    args = dict(
        value=value,
        ratio=ratio if isinstance(ratio, tuple) else (ratio, ratio - 0.1, ratio + 0.1),
        rollout_return_lo=rollout_lo,
        random_return_hi=random_hi,
        optimum=0.145,
        n_tasks=n_tasks,
        success_rate=0.676,
        optimal_success_rate=0.75,
        bellman_updates=22_508_544,
        train_wall_s=537.3,
    )
    return claims.c5_verdict(**{**args, **kw})


def test_c5_branches():
    assert c5(ratio=0.9).verdict == "reproduced"  # the bound itself counts
    assert c5(ratio=0.95, value=(-1, -1.1, -0.9)).verdict == "reproduced"  # ratio alone decides
    v = c5(ratio=0.312)
    assert v.verdict == "partly"
    assert v.note == (
        "exact mean value of the greedy policy over 1000 fixed tasks; ratio to optimum 0.312 "
        "[0.212, 0.412] (rule: >= 0.9 reproduced); success 0.676 vs optimal 0.750; 2.25e+07 "
        "Bellman updates in 537 s of training"
    )
    assert (v.ours, v.ci95, v.optimum) == (0.1, (0.05, 0.15), 0.145)
    assert c5(rollout_lo=-0.6).verdict == "not reproduced"  # rollouts not above random
    # Touching: the exact value's, or the rollouts', lower bound equals the random policy's
    # upper bound.
    assert c5(value=(0.1, 0.03, 0.17), random_hi=0.03).verdict == "not reproduced"
    assert c5(random_hi=0.04).verdict == "not reproduced"
    assert c5(random_hi=0.0399).verdict == "partly"


def test_c5_one_task():
    v = c5(ratio=0.95, value=(0.1, 0.1, 0.1), n_tasks=1)
    assert v.verdict == "partly" and v.note.endswith(
        "of training; one task: no 95% interval, so the verdict is at most partly"
    )


def test_c5_checks_its_inputs():
    with pytest.raises(ValueError, match=r"success_rate must be in \[0, 1\]"):
        c5(success_rate=1.5)
    with pytest.raises(ValueError, match="n_tasks must be an integer >= 1"):
        c5(n_tasks=0)
    with pytest.raises(ValueError, match=r"ratio\[1:\] must have lo <= hi"):
        c5(ratio=(0.5, 0.6, 0.4))
    with pytest.raises(ValueError, match=r"value\[1\] must be a finite number"):
        c5(value=(0.1, float("nan"), 0.2))
    with pytest.raises(ValueError, match="random_return_hi must be a finite number"):
        c5(random_hi=None)


# --------------------------------------------------------------------------------- C8
def c8(curriculum, plain, n_seeds=3):
    return claims.c8_verdict(
        curriculum=curriculum,
        plain=plain,
        n_seeds=n_seeds,
        curve_mean_curriculum=-0.2854280406,
        curve_mean_plain=-0.1923654718,
        optimum=0.135,
        eval_tasks=300,
        env_steps=4_000_000,
    )


def test_c8_branches():
    v = c8((0.2, 0.15, 0.25), (0.0, -0.05, 0.05))
    assert v.verdict == "reproduced"
    assert v.note == (
        "final greedy policy's exact value on 300 level-3 tasks after 4,000,000 env steps, "
        "3 seeds; plain DQN 0.0000 [-0.0500, 0.0500]; mean rollout return over the curve "
        "-0.2854 (curriculum) vs -0.1924 (plain DQN)"
    )
    assert (v.ours, v.ci95, v.optimum) == (0.2, (0.15, 0.25), 0.135)
    assert c8((0.2, 0.0, 0.4), (0.0, -0.1, 0.1)).verdict == "partly"  # overlapping
    assert c8((0.0, -0.1, 0.1), (0.2, 0.1, 0.3)).verdict == "not reproduced"
    assert c8((0.1, 0.0, 0.2), (0.1, 0.0, 0.2)).verdict == "not reproduced"  # level


def test_c8_touching_intervals_are_not_separated():
    assert c8((0.2, 0.1, 0.3), (0.0, -0.1, 0.1)).verdict == "partly"


def test_c8_one_seed_per_method():
    v = c8((0.2, 0.2, 0.2), (0.0, 0.0, 0.0), n_seeds=1)
    assert v.verdict == "partly" and v.note.endswith(
        "(plain DQN); one seed per method: no 95% interval, so the verdict is at most partly"
    )


def test_c8_checks_its_inputs():
    with pytest.raises(ValueError, match="plain must be"):
        c8((0.2, 0.1, 0.3), (0.0, 0.1))
    with pytest.raises(ValueError, match="env_steps must be an integer"):
        claims.c8_verdict(
            curriculum=(0, 0, 0),
            plain=(0, 0, 0),
            n_seeds=2,
            curve_mean_curriculum=0,
            curve_mean_plain=0,
            optimum=0,
            eval_tasks=30,
            env_steps=5120.0,
        )


# --------------------------------------------------------------------------------- C9
WIN, LOSS, TOUCH = (0.3, 0.1, 0.5), (0.1, -0.1, 0.3), (0.2, 0.0, 0.4)


def c9(vs_as_given, vs_random, n_scenarios=200):
    return claims.c9_verdict(
        gains_vs_as_given=dict(zip((2, 3, 4), vs_as_given, strict=True)),
        gains_vs_random=dict(zip((2, 3, 4), vs_random, strict=True)),
        ga_fraction=0.557,
        ga_fraction_ci95=[0.46, 0.65],
        n_scenarios=n_scenarios,
    )


def test_c9_branches():
    v = c9([WIN] * 3, [WIN] * 3)
    assert v.verdict == "reproduced"
    assert v.note == (
        "ours: the GA's expected return as a fraction of the exact optimum, 3 drones; "
        "significant wins over both baselines by drone count: 2: yes, 3: yes, 4: yes"
    )
    assert (v.ours, v.ci95, v.optimum) == (0.557, (0.46, 0.65), 1.0)
    v = c9([WIN, WIN, LOSS], [WIN, LOSS, WIN])  # a win needs both baselines
    assert v.verdict == "partly" and v.note.endswith("2: yes, 3: no, 4: no")
    assert c9([LOSS] * 3, [WIN] * 3).verdict == "not reproduced"


def test_c9_a_gain_interval_touching_zero_is_no_win():
    v = c9([WIN, TOUCH, WIN], [WIN, WIN, TOUCH])
    assert v.verdict == "partly" and v.note.endswith("2: yes, 3: no, 4: no")


def test_c9_one_scenario():
    point = (0.3, 0.3, 0.3)
    v = c9([point] * 3, [point] * 3, n_scenarios=1)
    assert v.verdict == "partly" and v.note.endswith("4: yes" + ONE_SCENARIO)


def test_c9_checks_its_inputs():
    with pytest.raises(ValueError, match="the same drone counts"):
        claims.c9_verdict(
            gains_vs_as_given={2: WIN, 3: WIN},
            gains_vs_random={3: WIN, 2: WIN},
            ga_fraction=0.5,
            ga_fraction_ci95=[0.4, 0.6],
            n_scenarios=8,
        )
    with pytest.raises(ValueError, match="gains_vs_random must map drone counts"):
        claims.c9_verdict(
            gains_vs_as_given={2: WIN},
            gains_vs_random={},
            ga_fraction=0.5,
            ga_fraction_ci95=[0.4, 0.6],
            n_scenarios=8,
        )
    with pytest.raises(ValueError, match=r"gains_vs_random\[4\] must have lo <= mean <= hi"):
        c9([WIN] * 3, [WIN, WIN, (0.1, 0.2, 0.3)])


# -------------------------------------------------------------------------------- C10
def c10(gain, as_given_mean=1.0, n_scenarios=200, optimum=4.0):
    return claims.c10_verdict(
        gain=gain,
        as_given_mean=as_given_mean,
        optimum=optimum,
        ga_fraction=0.667,
        policy_optimal_fraction=0.793,
        greedy_nearest_fraction=0.6671,
        n_scenarios=n_scenarios,
    )


def test_c10_relative_gain():
    v = c10((0.16, 0.1, 0.2))
    assert v.verdict == "reproduced"
    assert v.note == (
        "relative gain of the GA over as given (mean as-given return 1.000); the gain is 4.0% "
        "of the exact optimum's return; GA at 66.7% of the exact optimum, best for this policy "
        "79.3%, greedy nearest 66.7%"
    )
    assert (v.ours, v.ci95, v.optimum) == (0.16, (0.1, 0.2), 4.0)
    assert c10((0.2, 0.15, 0.25)).verdict == "reproduced"  # a bound at +15% contains it
    assert c10((0.1, 0.05, 0.15)).verdict == "reproduced"
    v = c10((1.0, 0.6, 1.4), as_given_mean=2.0)  # +50% [+30%, +70%]
    assert (v.verdict, v.ours, v.ci95) == ("partly", 0.5, (0.3, 0.7))
    assert c10((0.05, 0.0, 0.1)).verdict == "not reproduced"  # touching 0 is no gain
    assert c10((-0.1, -0.2, 0.0)).verdict == "not reproduced"


def test_c10_absolute_gain_over_a_non_positive_base():
    v = c10((1.69, 0.98, 2.40), as_given_mean=-8.417)
    assert (v.verdict, v.ours, v.ci95) == ("partly", 1.69, (0.98, 2.40))
    assert v.note.startswith(
        "absolute gain of the GA over as given: the mean as-given return -8.417 is not "
        "positive, so no relative gain exists; GA at 66.7%"
    )
    assert c10((0.15, 0.1, 0.2), as_given_mean=0.0).note.startswith("absolute gain")
    assert c10((0.1, 0.0, 0.2), as_given_mean=-1.0).verdict == "not reproduced"  # touching 0
    # Never "reproduced" without a relative gain, even at +0.15 absolute.
    assert c10((0.15, 0.1, 0.2), as_given_mean=-1.0).verdict == "partly"
    assert c10((0.15, 0.1, 0.2), as_given_mean=-1.0, optimum=0.0).verdict == "partly"


def test_c10_one_scenario():
    v = c10((0.15, 0.15, 0.15), n_scenarios=1)
    assert v.verdict == "partly" and v.note.endswith("66.7%" + ONE_SCENARIO)


def test_c10_checks_its_inputs():
    with pytest.raises(ValueError, match="optimum must not be 0"):
        c10((0.15, 0.1, 0.2), optimum=0.0)
    with pytest.raises(ValueError, match="as_given_mean must be a finite number"):
        c10((0.15, 0.1, 0.2), as_given_mean=float("inf"))
    with pytest.raises(ValueError, match="n_scenarios must be an integer >= 1"):
        c10((0.15, 0.1, 0.2), n_scenarios=0)


# -------------------------------------------------------------------------------- C11
def c11(wall_s, n_scenarios=200):
    return claims.c11_verdict(
        wall_s=wall_s,
        n_scenarios=n_scenarios,
        generations_mean=25.95,
        latency_10_ms=0.338678,
        latency_1000_ms=3.55842,
    )


def test_c11_branches():
    v = c11((0.331, 0.3185, 0.3442))
    assert v.verdict == "reproduced"
    assert v.note == (
        "seconds per 10-drone GA assignment on this 2-core CPU, 200 scenarios, 25.9 generations "
        "on average (the paper: 344 s); one joint decision takes 0.34 ms for 10 drones and "
        "3.56 ms for 1000 (100 episodes of 10, one batch)"
    )
    assert (v.ours, v.ci95, v.optimum) == (0.331, (0.3185, 0.3442), None)
    assert c11((300.0, 250.0, 400.0)).verdict == "not reproduced"
    limit = claims.PAPER_C11_SECONDS
    assert c11((limit - 1, limit - 2, limit)).verdict == "not reproduced"  # touching the bound


def test_c11_one_scenario():
    v = c11((0.06, 0.06, 0.06), n_scenarios=1)
    assert v.verdict == "partly" and v.note.endswith("one batch)" + ONE_SCENARIO)
    assert c11((1000.0, 1000.0, 1000.0), n_scenarios=1).verdict == "not reproduced"


def test_c11_checks_its_inputs():
    with pytest.raises(ValueError, match="must be >= 0"):
        c11((-1.0, -2.0, 0.0))
    with pytest.raises(ValueError, match="wall_s must be"):
        c11(0.3)


# -------------------------------------------------------------------------------- C12
def c12(picked, delivered, n_scenarios=200):
    return claims.c12_verdict(
        picked_mean=picked,
        delivered=delivered,
        optimum_delivered=5.135,
        optimum_picked=9.435,
        n_scenarios=n_scenarios,
    )


def test_c12_branches():
    v = c12(8.835, (3.98, 3.78, 4.18))
    assert v.verdict == "not reproduced"
    assert v.note == (
        "mean packets delivered at t = 14 with the GA's assignment over 200 scenarios; mean "
        "picked 8.84; the exact optimum (exact assignment, exact policy) delivers 5.13 and "
        "picks 9.44 by then"
    )
    assert (v.ours, v.ci95, v.optimum) == (3.98, (3.78, 4.18), 5.135)
    assert c12(9.0, (9.0, 8.5, 9.5)).verdict == "reproduced"  # exactly 1 away counts
    assert c12(10.0, (7.0, 6.5, 7.5)).verdict == "reproduced"
    assert c12(8.9, (8.0, 7.5, 8.5)).verdict == "partly"  # picked too few
    assert c12(10.0, (6.0, 5.5, 6.5)).verdict == "partly"
    assert c12(10.0, (5.0, 4.5, 5.5)).verdict == "not reproduced"  # "above 5" is strict


def test_c12_one_scenario():
    v = c12(10.0, (8.0, 8.0, 8.0), n_scenarios=1)
    assert v.verdict == "partly" and v.note.endswith("by then" + ONE_SCENARIO)


def test_c12_checks_its_inputs():
    with pytest.raises(ValueError, match="picked_mean must be a finite number"):
        c12("10", (8.0, 7.0, 9.0))
    with pytest.raises(ValueError, match="delivered must have lo <= mean <= hi"):
        c12(10.0, (8.0, 8.5, 9.0))


# ------------------------------------------------------------------------- C4, C6, C7
def c4(ratios, n_seeds=3):
    pairs = {n: (0.8, 0.7, 0.9) for n in ratios if n > 1}
    gains = {n: (0.0, -0.1, 0.1) for n in pairs}
    updates = {n: 1e6 for n in ratios}
    return claims.c4_verdict(
        ratios=ratios, decomposition=pairs, gains=gains, n_seeds=n_seeds, updates=updates
    )


def test_c4_branches():
    good, fair, poor = (0.95, 0.92, 0.98), (0.8, 0.7, 0.9), (0.5, 0.4, 0.6)
    assert c4({1: good, 2: good, 3: good, 4: good}).verdict == "reproduced"
    assert c4({1: good, 2: poor, 3: poor, 4: poor}).verdict == "partly"  # one drone count
    assert c4({1: fair, 2: fair, 3: fair, 4: fair}).verdict == "partly"  # all >= 0.75
    v = c4({1: fair, 2: fair, 3: poor, 4: fair})
    assert v.verdict == "not reproduced"
    assert (v.ours, v.ci95, v.details["worst"]) == (0.5, (0.4, 0.6), 3)
    edge = c4({1: (0.9, 0.8, 1.0), 2: (0.9, 0.8, 1.0)})  # exactly the bar is in (inclusive)
    assert edge.verdict == "reproduced"
    assert "2 drones: 0.900 [0.800, 1.000] (decomposition alone 0.800" in edge.note
    ratios = {1: good, 2: fair}
    kept = claims.c4_verdict(
        ratios=ratios,
        decomposition={2: fair},
        gains={2: (0.0, -0.1, 0.1)},
        n_seeds=3,
        updates={1: 2e6, 2: 1e6},
        kept=True,
    )
    assert kept.note.startswith("kept network's (chosen on validation tasks) greedy return")
    assert "1 drone: 0.950 [0.920, 0.980] after 2e+06" in kept.note
    assert "in runs of 1e+06 Bellman updates" in kept.note


def test_c4_one_seed_and_inputs():
    assert c4({1: (0.95, 0.95, 0.95)}, n_seeds=1).verdict == "partly"
    with pytest.raises(ValueError, match="ratios must map"):
        claims.c4_verdict(ratios={}, decomposition={}, gains={}, n_seeds=3, updates={})
    with pytest.raises(ValueError, match=r"ratios\[2\] must have lo <= mean"):
        c4({2: (0.5, 0.6, 0.7)})
    with pytest.raises(ValueError, match="same drone counts"):
        claims.c4_verdict(
            ratios={2: (0.5, 0.4, 0.6)},
            decomposition={2: (0.5, 0.4, 0.6)},
            gains={3: (0.0, -0.1, 0.1)},
            n_seeds=3,
            updates={2: 1},
        )


def c6(at_paper, final, joint, gain=(0.0, -0.1, 0.1), n_seeds=3):
    return claims.c6_verdict(
        correction_at_paper=at_paper,
        correction_final=final,
        joint_final=joint,
        gain=gain,
        decomposition=0.33,
        budget=3e6,
        n_seeds=n_seeds,
    )


def test_c6_branches():
    fails = (-1.0, -1.5, -0.5)
    good = (0.92, 0.9, 0.95)
    assert c6(good, good, fails).verdict == "reproduced"
    assert c6(good, good, (0.6, 0.4, 0.8)).verdict == "not reproduced"  # joint DQN does not fail
    low = (0.3, 0.2, 0.4)
    assert c6(low, low, fails).verdict == "partly"  # beats joint DQN, no loss to the decomposition
    assert c6(low, low, fails, gain=(-0.1, -0.2, -0.05)).verdict == "not reproduced"
    assert c6(low, (0.3, -0.5, 0.4), fails).verdict == "not reproduced"  # overlaps the joint DQN
    v = c6(None, low, fails)  # the budget ended before 2e6
    assert v.verdict == "partly" and "at the end (3e+06)" in v.note and v.ours == 0.3
    assert c6(good, good, fails, n_seeds=1).verdict == "partly"
    kept = claims.c6_verdict(
        correction_at_paper=good,
        correction_final=low,
        joint_final=fails,
        gain=(0.0, -0.1, 0.1),
        decomposition=0.33,
        budget=3e6,
        n_seeds=3,
        kept=True,
    )
    assert "kept network (chosen on validation tasks, runs of 3e+06 updates) 0.300" in kept.note
    with pytest.raises(ValueError, match="joint_final"):
        c6(good, good, (0.1, 0.2, 0.0))


def c7(at_paper, final, gain, budget=3e6):
    return claims.c7_verdict(
        correction_at_paper=at_paper,
        correction_final=final,
        gain=gain,
        decomposition=0.2,
        budget=budget,
        n_seeds=3,
    )


def test_c7_branches():
    up, flat = (0.1, 0.05, 0.2), (0.0, -0.1, 0.1)
    assert c7((0.95, 0.9, 1.0), (0.95, 0.9, 1.0), up, budget=4e7).verdict == "reproduced"
    assert c7(None, (0.95, 0.9, 1.0), flat).verdict == "reproduced"  # converged sooner
    v = c7(None, (0.3, 0.2, 0.4), up)
    assert v.verdict == "partly" and "12x short of the paper's 3.5e7" in v.note
    assert c7(None, (0.3, 0.2, 0.4), flat).verdict == "not reproduced"
    assert c7(None, (0.3, 0.2, 0.4), (0.05, 0.0, 0.1)).verdict == "not reproduced"  # touches 0
    kept = claims.c7_verdict(
        correction_at_paper=None,
        correction_final=(0.3, 0.2, 0.4),
        gain=up,
        decomposition=0.2,
        budget=3e6,
        n_seeds=3,
        kept=True,
    )
    assert kept.note.startswith("deep correction's kept network (chosen on validation tasks, runs")


def test_every_rule_returns_a_known_verdict():
    verdicts = {
        c1([100], [300]).verdict,
        c2(3).verdict,
        c8((0, -1, 1), (0, -1, 1)).verdict,
        c12(10.0, (8.0, 7.0, 9.0)).verdict,
    }
    assert verdicts <= set(VERDICTS)


# ------------------------------------------------------------- agreement with results files
REPO_ROOT = Path(__file__).resolve().parents[1]
RESULT_DIRS = {
    # The smoke results of the notebooks before they called these rules (a saved copy).
    "before-smoke": Path("/tmp/before/results"),
    # The committed full-profile results.
    "committed-full": REPO_ROOT / "results",
}


@pytest.fixture(params=list(RESULT_DIRS), ids=list(RESULT_DIRS))
def results_dir(request):
    return RESULT_DIRS[request.param]


def load(results_dir: Path, stem: str) -> dict:
    path = results_dir / f"{stem}.json"
    if not path.is_file():
        pytest.skip(f"no {path}")
    return json.loads(path.read_text())


def assert_same(v: Verdict, claim: dict, optimum: bool = True):
    """The verdict, note, ours and ci95 (and optimum) a notebook would record from ``v``."""
    assert v.verdict == claim["verdict"]
    assert v.note == claim["note"]
    assert v.ours == claim["ours"]
    assert (None if v.ci95 is None else list(v.ci95)) == claim["ci95"]
    if optimum:
        assert v.optimum == claim["optimum"]


def test_results_02_dqn(results_dir):
    data = load(results_dir, "02_dqn")
    metrics, recorded = data["metrics"], data["claims"]
    record = tuning.check_record(metrics["tuning"]["C1"])
    arms = metrics["c1_network_sizes"]
    assert arms["chosen"]["settings"] == record["chosen"]
    assert arms["chosen"]["small"]["seeds"] == record["seeds"]
    optimum = load(results_dir, "01_mdp")["metrics"]["rendezvous_mean_optimal_value"]

    def verdict(sizes):
        return claims.c1_verdict(
            large_steps=sizes["large"]["steps_to_95pct"],
            small_steps=sizes["small"]["steps_to_95pct"],
            budget=sizes["small"]["budget_env_steps"],
            small_final=sizes["small"]["final_return"],
            optimum=optimum,
            large_share=sizes["large"]["share_of_tabular"],
            small_share=sizes["small"]["share_of_tabular"],
        )

    v, claim = verdict(arms["chosen"]), recorded["C1"]
    prefix = "settings chosen by the tuning protocol (metrics.tuning.C1): "
    assert claim["note"] == f"{prefix}{trial_label(record['chosen'])}; {v.note}"
    assert_same(dataclasses.replace(v, note=claim["note"]), claim)
    if "hand-set" in arms:
        old = verdict(arms["hand-set"])
        assert (claim["earlier"]["verdict"], claim["earlier"]["note"]) == (old.verdict, old.note)
    else:
        assert record["chosen"] == HAND_SET_02 and "earlier" not in claim
    table2, rank = metrics["table2"], metrics["table2_paper_best_rank"]
    paper_row = table2[rank - 1]
    assert {k: paper_row[k] for k in claims.PAPER_C2_BEST} == claims.PAPER_C2_BEST
    args = dict(
        paper_rank=rank, n_configs=len(table2), best=table2[0], paper_mse_ci95=paper_row["mse_ci95"]
    )
    # The grid's seeds per config are not in the file; with more than one the note is today's.
    assert_same(claims.c2_verdict(**args, n_seeds=2), recorded["C2"])
    one = claims.c2_verdict(**args, n_seeds=1)  # the smoke grid search runs one seed
    assert one.note.startswith(recorded["C2"]["note"] + "; one seed per config")
    if recorded["C2"]["verdict"] != "reproduced":
        assert one.verdict == recorded["C2"]["verdict"]


def test_results_03_per(results_dir):
    data = load(results_dir, "03_per")
    metrics, recorded = data["metrics"], data["claims"]
    steps = {
        float(key.removeprefix("alpha_")): entry["bellman_updates"]["values"]
        for key, entry in metrics["per_steps_to_95pct"].items()
    }
    budget = metrics["per_trend"]["budget_bellman_updates"]
    record = tuning.check_record(metrics["tuning"]["C3"])
    assert metrics["per_config"]["settings"] == record["chosen"]
    assert record["seeds"] == data["seeds"]
    v, claim = claims.c3_verdict(steps_by_alpha=steps, budget=budget), recorded["C3"]
    prefix = "settings chosen by the tuning protocol at alpha 0 (metrics.tuning.C3): "
    assert claim["note"] == f"{prefix}{trial_label(record['chosen'])}; {v.note}"
    assert_same(dataclasses.replace(v, note=claim["note"]), claim)

    s = metrics["single_agent_10x10"]
    record = tuning.check_record(metrics["tuning"]["C5"])
    assert s["settings"] == record["chosen"] and s["seeds"] == record["seeds"]
    v = claims.c5_verdict(
        value=(s["exact_value_mean"], *s["exact_value_ci95"]),
        ratio=(s["exact_ratio_to_optimum"], *s["exact_ratio_ci95"]),
        rollout_return_lo=s["return_ci95"][0],
        random_return_hi=s["random_return_ci95"][1],
        optimum=s["optimum_mean"],
        n_tasks=s["n_tasks"],
        success_rate=s["success_rate"],
        optimal_success_rate=s["optimal_success_rate"],
        bellman_updates=s["bellman_updates"],
        train_wall_s=s["wall_s"],
    )
    claim = recorded["C5"]
    prefix = "settings chosen by the tuning protocol (metrics.tuning.C5): "
    n_seeds = len(s["seeds"])
    seeds = f"{n_seeds} seed{'s' if n_seeds > 1 else ''}"
    assert claim["note"] == f"{prefix}{trial_label(record['chosen'])}; {seeds}; {v.note}"
    assert_same(dataclasses.replace(v, note=claim["note"]), claim)


def test_results_04_correction(results_dir):
    data = load(results_dir, "04_correction")
    metrics, recorded = data["metrics"], data["claims"]
    settings, base = metrics["settings"], metrics["base_5x5"]

    def curve_at(key, x):
        exact = settings[key]["decomposition"]["exact_ratio"]["values"]
        return corrected_ratio_at(metrics["curves"][key], exact, x)

    def others(prefix):
        return other_bases(settings, prefix)

    n_seeds = len(data["seeds"])
    kept = "last" in settings["10x10_n3"]  # the figures are each run's kept network
    v = claims.c4_verdict(
        ratios={
            1: mean_ci95(base["exact_ratio"]["values"]),
            **{n: triple(settings[f"5x5_n{n}"]["corrected_ratio"]) for n in (2, 3, 4)},
        },
        decomposition={
            n: triple(settings[f"5x5_n{n}"]["decomposition"]["exact_ratio"]) for n in (2, 3, 4)
        },
        gains={n: triple(settings[f"5x5_n{n}"]["gain"]) for n in (2, 3, 4)},
        n_seeds=n_seeds,
        updates={
            1: base["bellman_updates"],
            **{n: settings[f"5x5_n{n}"]["bellman_updates"] for n in (2, 3, 4)},
        },
        other_bases={
            f"{n} drones, {label}": value
            for n in (2, 3, 4)
            for label, value in others(f"5x5_n{n}").items()
        },
        kept=kept,
    )
    assert_same(v, recorded["C4"])
    three = settings["10x10_n3"]
    v = claims.c6_verdict(
        correction_at_paper=curve_at("10x10_n3", 2e6),
        correction_final=triple(three["corrected_ratio"]),
        joint_final=triple(settings["10x10_n3_joint"]["final_ratio"]),
        gain=triple(three["gain"]),
        decomposition=three["decomposition"]["exact_ratio"]["mean"],
        budget=three["bellman_updates"],
        n_seeds=n_seeds,
        other_bases=others("10x10_n3"),
        kept=kept,
    )
    assert_same(v, recorded["C6"])
    five = settings["10x10_n5"]
    v = claims.c7_verdict(
        correction_at_paper=curve_at("10x10_n5", 3.5e7),
        correction_final=triple(five["corrected_ratio"]),
        gain=triple(five["gain"]),
        decomposition=five["decomposition"]["exact_ratio"]["mean"],
        budget=five["bellman_updates"],
        n_seeds=n_seeds,
        other_bases=others("10x10_n5"),
        kept=kept,
    )
    assert_same(v, recorded["C7"])


def test_results_05_curriculum(results_dir):
    data = load(results_dir, "05_curriculum")
    metrics, recorded = data["metrics"], data["claims"]
    c8, level3 = metrics["c8"], metrics["levels"][-1]
    # The run's env steps are not in the metrics: read from the note (no rule depends on it).
    env_steps = int(
        re.search(r"after ([\d,]+) env steps", recorded["C8"]["note"])[1].replace(",", "")
    )
    v = claims.c8_verdict(
        curriculum=c8["curriculum"]["final_exact_value"],
        plain=c8["plain DQN"]["final_exact_value"],
        n_seeds=len(c8["curriculum"]["seeds"]),
        curve_mean_curriculum=c8["curriculum"]["curve_mean_return"],
        curve_mean_plain=c8["plain DQN"]["curve_mean_return"],
        optimum=level3["optimum"],
        eval_tasks=level3["tasks"],
        env_steps=env_steps,
    )
    records = {arm: tuning.check_record(r) for arm, r in metrics["tuning"]["C8"].items()}
    assert list(records) == ["curriculum", "plain"]
    # Equal tuning: the same space, budget, metric and seeds for both arms.
    for key in ("space", "budget", "metric", "tuning_seeds", "seeds"):
        assert records["curriculum"][key] == records["plain"][key], key
    for arm, name in (("curriculum", "curriculum"), ("plain", "plain DQN")):
        assert c8[name]["settings"] == records[arm]["chosen"]
        assert c8[name]["seeds"] == records[arm]["seeds"]
    chosen = "; ".join(f"{arm} {trial_label(r['chosen'])}" for arm, r in records.items())
    prefix = f"settings chosen by each arm's tuning protocol (metrics.tuning.C8): {chosen}; "
    assert recorded["C8"]["note"] == prefix + v.note
    assert_same(dataclasses.replace(v, note=recorded["C8"]["note"]), recorded["C8"])


def test_results_06_ga(results_dir):
    data = load(results_dir, "06_ga")
    metrics, recorded = data["metrics"], data["claims"]
    # The scenario count per drone count is not in the metrics: read from C11's note.
    n_scenarios = int(re.search(r", (\d+) scenarios,", recorded["C11"]["note"])[1])
    gains = metrics["ga_paired_gains"]
    ga3 = metrics["assignment"]["3"]["ga"]
    v = claims.c9_verdict(
        gains_vs_as_given={int(n): g["vs_as_given"] for n, g in gains.items()},
        gains_vs_random={int(n): g["vs_random"] for n, g in gains.items()},
        ga_fraction=ga3["fraction_of_optimum"],
        ga_fraction_ci95=ga3["fraction_ci95"],
        n_scenarios=n_scenarios,
    )
    assert_same(v, recorded["C9"])
    # C10: the paired gain interval of 10 drones is not in the metrics (only 2-4 drones are).
    ga10, latency = metrics["ga_10_agents"], metrics["decision_latency_ms"]
    v = claims.c11_verdict(
        wall_s=(ga10["wall_s_mean"], *ga10["wall_s_ci95"]),
        n_scenarios=n_scenarios,
        generations_mean=ga10["generations_mean"],
        latency_10_ms=latency["10 drones"],
        latency_1000_ms=latency["1000 drones"],
    )
    assert_same(v, recorded["C11"])
    t14 = metrics["t14_counts"]
    v = claims.c12_verdict(
        picked_mean=t14["ga"]["picked_mean"][0],
        delivered=t14["ga"]["delivered_mean"],
        optimum_delivered=t14["optimum"]["delivered_mean"][0],
        optimum_picked=t14["optimum"]["picked_mean"][0],
        n_scenarios=n_scenarios,
    )
    assert_same(v, recorded["C12"])


def test_results_06_and_07_read_the_critic_not_the_logits(results_dir):
    """Hungarian on the policy's values reads the critic (``hungarian_value``), which tracks the
    policy's exact values far better than the actor's logits; no logits variant is left."""
    ga, scaling_run = load(results_dir, "06_ga"), load(results_dir, "07_scaling")
    critic = ga["metrics"]["critic"]
    assert critic["critic"]["corr"] > critic["logits"]["corr"]
    assert critic["critic"]["rmse"] < critic["logits"]["rmse"]
    for n, row in ga["metrics"]["assignment"].items():
        assert "hungarian_value" in row and "hungarian_q" not in row, n
        assert row["hungarian_value"]["return_mean"] <= row["policy_optimal"]["return_mean"] + 1e-9
    methods = {r["method"] for r in scaling_run["metrics"]["fleet_size"]}
    assert "hungarian_value" in methods and "hungarian_q" not in methods
    dispatchers = {r["dispatcher"] for r in scaling_run["metrics"]["continuous_operation"]}
    assert "hungarian_value" in dispatchers and "hungarian_q" not in dispatchers


def test_results_07_continuous_operation(results_dir):
    """Notebook 07's continuous operation: every row has the run's length, the upper bound and
    its fraction, the windows of the run; the fuel-aware dispatchers are named so, and the
    stranded cost is the one its tuning record chose, on seeds other than the reported one."""
    data = load(results_dir, "07_scaling")
    metrics = data["metrics"]
    record = tuning.check_record(metrics["tuning"]["stranded"])
    assert record["chosen"]["stranded"] in scaling.STRANDED_SPACE
    assert record["chosen"]["stranded"] == STRANDED  # the library's default is the chosen cost
    assert not set(record["tuning_seeds"]) & set(data["seeds"])
    rows = metrics["continuous_operation"]
    names = {r["dispatcher"] for r in rows}
    assert {n for n in names if "fuel_aware" in n} >= {"hungarian_fuel_aware"}
    assert {"greedy_nearest", "hungarian_myopic"} <= names
    for r in rows:
        assert r["steps"] >= scaling.WINDOW
        assert len(r["windows"]) == -(-r["steps"] // scaling.WINDOW)
        assert 0 < r["upper_bound"] <= 100 * r["rate"] + 1e-9
        fraction = r["deliveries_per_100"]["mean"] / r["upper_bound"]
        assert r["upper_bound_fraction"]["mean"] == pytest.approx(fraction)
    risk = metrics["least_risk"]
    assert list(risk["share_at_most"]) == [str(t) for t in scaling.RISK_THRESHOLDS]
    # The frontier runs the same dispatcher on the same arrivals at each cost: at the chosen
    # cost it is the fuel-aware row itself.
    frontier = metrics["stranded_frontier"]
    assert sorted({r["stranded"] for r in frontier}) == sorted(scaling.FRONTIER_STRANDED)
    assert {r["rate"] for r in frontier} == {r["rate"] for r in rows}
    fuel_aware = {r["rate"]: r for r in rows if r["dispatcher"] == "hungarian_fuel_aware"}
    for point in (r for r in frontier if r["stranded"] == STRANDED):
        row = fuel_aware[point["rate"]]
        for metric in scaling.DISPATCH_METRICS:
            assert point[metric] == row[metric], metric


def test_the_drone_learner_is_the_winner_of_its_protocol():
    """``profiles.ppo_config("full")`` is the candidate that learnt the most in the same
    training time (``benchmarks/ppo_levers.py``), on tuning seeds that no reported run uses and
    on tuning tasks of their own seed."""
    from dronelib.learn.curriculum import EVAL_SEED
    from dronelib.study.profiles import ppo_config, sizes

    record = load(REPO_ROOT / "results", "ppo_levers")
    candidates, protocol = record["candidates"], record["protocol"]
    best = max(candidates, key=lambda k: candidates[k]["mean_ratio_to_optimum"])
    assert record["winner"] == best and len(candidates) > 1
    config = ppo_config("full")
    for key, value in candidates[best]["change"].items():
        got = getattr(config, key)
        assert (list(got) if isinstance(got, tuple) else got) == value, key
    for row in candidates.values():
        ratios = [run["ratio_to_optimum"] for run in row["runs"]]
        assert row["mean_ratio_to_optimum"] == pytest.approx(np.mean(ratios))
        assert [run["seed"] for run in row["runs"]] == protocol["tuning_seeds"]
    reported = range(sizes("05_curriculum", "full").n_seeds)
    assert not set(protocol["tuning_seeds"]) & set(reported)
    # Notebook 05 scores on EVAL_SEED's tasks and on its policy tasks (seed + 1000).
    assert protocol["tuning_task_seed"] not in (EVAL_SEED, *(s + 1000 for s in reported))


@pytest.mark.parametrize("name", ["ppo_levers_float32", "ppo_levers_float32_840s"])
def test_the_float32_lever_rounds_are_time_sized_on_tuning_seeds(name):
    """``benchmarks/ppo_levers.py --float32`` records (a protocol of their own, apart from the
    study's ``ppo_levers.json``): every candidate ran on every tuning seed, none of them a
    reported seed; its mean is the mean of its runs, and the winner has the highest mean."""
    from dronelib.study.profiles import sizes

    record = load(REPO_ROOT / "results", name)
    protocol, candidates = record["protocol"], record["candidates"]
    assert protocol["float32"] is True
    assert not set(protocol["tuning_seeds"]) & set(range(sizes("05_curriculum", "full").n_seeds))
    for key, row in candidates.items():
        assert [run["seed"] for run in row["runs"]] == protocol["tuning_seeds"], key
        ratios = [run["ratio_to_optimum"] for run in row["runs"]]
        assert row["mean_ratio_to_optimum"] == pytest.approx(np.mean(ratios)), key
    assert record["winner"] == max(candidates, key=lambda k: candidates[k]["mean_ratio_to_optimum"])


def test_the_equal_steps_record_scores_every_run_alike_on_tuning_seeds():
    """``results/ppo_equal_steps.json`` (``benchmarks/ppo_equal_steps.py``): every run has the
    protocol's env steps, on tuning seeds that no reported run uses, and each candidate's mean
    is the mean of its runs."""
    from dronelib.study.profiles import sizes

    record = load(REPO_ROOT / "results", "ppo_equal_steps")
    protocol = record["protocol"]
    reported = set(range(sizes("05_curriculum", "full").n_seeds))
    assert not set(protocol["tuning_seeds"]) & reported
    for name, row in record["candidates"].items():
        seeds = [run["seed"] for run in row["runs"]]
        assert len(set(seeds)) == len(seeds) and set(seeds) <= set(protocol["tuning_seeds"]), name
        assert all(run["env_steps"] == protocol["env_steps"] for run in row["runs"]), name
        ratios = [run["ratio_to_optimum"] for run in row["runs"]]
        assert row["mean_ratio_to_optimum"] == pytest.approx(np.mean(ratios)), name
