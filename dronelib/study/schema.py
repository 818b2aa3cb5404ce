"""The results schema: which metrics each notebook writes, and the shape of the ones read back.

Every notebook's metrics are one ``TypedDict`` (``NOTEBOOK_METRICS``): its keys are the closed
set of metric names the notebook may record, each with a type. ``StudyRun.metric`` checks a
metric against it when it is written, so a renamed or misspelled metric fails in the notebook
that writes it (and so in ``make test``'s smoke runs), not later in ``make report``; the
pipeline checks a results file against it when it reads one (``check_metrics``), so a file that
does not fit is named with the key that does not.

The types are what a reader of the results relies on. The metrics that the README's tables,
``study.scaling.training_costs`` or the claim rules read have a nested ``TypedDict``: its
required keys must be there with their types, and other keys may sit beside them (a notebook
records more than the report shows). A metric typed ``Any`` is free-form: only its name is
checked. ``float`` accepts an integer (JSON writes ``1.0`` as ``1``), never a bool.
"""

import types
import typing
from typing import Any, NotRequired, TypedDict

# ------------------------------------------------------------------------- shared pieces


class Interval(TypedDict):
    """A mean and its 95% interval (``common.stats.mean_ci95``); None where nothing ran."""

    mean: float | None
    ci95: list[float | None] | None


class TuningTrial(TypedDict):
    settings: dict[str, Any]
    scores: list[float | None]
    score: float | None


class TuningRecord(TypedDict):
    """One knob's tuning record (``study.tuning.TuningProtocol.record``)."""

    claim: str
    space: dict[str, list]
    budget: str
    metric: str
    trials: list[TuningTrial]
    chosen: dict[str, Any]
    tuning_seeds: list[int]
    seeds: list[int]


# ------------------------------------------------------------------- 05: the drone policy


class PolicyScore(TypedDict):
    """A single-drone policy scored exactly on fixed tasks (``solve.analysis``), with the
    training it cost; the README's drone-policy table reads it."""

    n_tasks: int
    return_mean: float
    return_ci95: list[float]
    optimum_mean: float
    ratio_to_optimum: float
    regret_mean: float
    normalized_score: float
    success_rate: float
    optimal_success_rate: float
    train_wall_s: float | None
    env_steps: NotRequired[float]
    learner: NotRequired[str]


class UpperBound(TypedDict, total=False):
    """The bench: the drone network fitted onto the exact optimal moves (the report shows what
    is there)."""

    ratio_to_optimum: float
    regret_mean: float
    gradient_steps: int
    loss: str
    states: str


# --------------------------------------------------------------------- 06: assignment


class MethodScore(TypedDict):
    return_mean: float
    fraction_of_optimum: NotRequired[float | None]


class CriticFit(TypedDict):
    corr: float
    rmse: float


class CriticTracking(TypedDict):
    """How the critic (and, for contrast, the actor's largest logit) tracks the policy's exact
    values on held-out tasks (``learn.critic.tracking_report``)."""

    n_tasks: int
    critic: CriticFit
    logits: CriticFit


# ------------------------------------------------------------------------ 07: scaling


class FleetRow(TypedDict):
    n_agents: int
    method: str
    seconds: list[float]
    fraction: list[float | None] | None


class ContinuousRow(TypedDict):
    rate: float
    dispatcher: str
    steps: int
    deliveries_per_100: Interval
    lost: Interval
    upper_bound_fraction: NotRequired[Interval | None]
    idle_share: NotRequired[Interval]


class FrontierRow(ContinuousRow):
    stranded: float
    sustained_per_100: Interval
    acceptance_share: NotRequired[float]
    acceptance_per_100: NotRequired[float]


class TrainingCost(TypedDict):
    key: str
    label: str
    notebook: str
    wall_s: float | None
    profile: str | None
    status: str


# ------------------------------------------------------------------- 04: deep correction


class LastNetwork(TypedDict):
    """A setting's last networks, beside the kept ones (``study.correction.setting_summary``)."""

    final_ratio: Interval
    gain: NotRequired[Interval]
    corrected_ratio: NotRequired[Interval]


class CorrectionSetting(TypedDict):
    """One setting of notebook 04 over its seeds (``study.correction.setting_summary``)."""

    seeds: list[int]
    final_ratio: Interval
    bellman_updates: int
    decomposition: dict[str, Any] | None
    gain: Interval | None
    corrected_ratio: Interval | None
    kept_bellman_updates: NotRequired[list[int]]
    last: NotRequired[LastNetwork | None]
    loaded: NotRequired[list[bool]]


# ------------------------------------------------------------------- one per notebook


class LeaderboardRow(TypedDict):
    """One learner on one suite, scored exactly (``study.leaderboard``)."""

    suite: str
    learner: str
    kind: str
    ratio_to_optimum: float
    ratio_ci95: list[float]
    regret_mean: float
    regret_ci95: list[float]
    normalized_score: float
    success_rate: float | None
    seeds: int
    n_tasks: int
    train_wall_s: float | None
    env_steps: int | None
    settings: str
    score_s: float


class MDPMetrics(TypedDict, total=False):
    aima_4x3_start_value: float
    optimal_10x10: Any
    rendezvous_mean_optimal_value: float
    rendezvous_states: int
    rendezvous_tabular_parameters: int
    state_actions_10_agents_log10: float
    states_per_agent_10x10: int


class DQNMetrics(TypedDict, total=False):
    c1_network_sizes: Any
    sb3_anchor: Any
    table2: Any
    table2_paper_best_rank: int
    tuning: dict[str, TuningRecord]


class PERMetrics(TypedDict, total=False):
    per_config: Any
    per_optimum_mean_v_star: float
    per_steps_to_95pct: Any
    per_trend: Any
    per_trend_hand_set: Any
    single_agent_10x10: Any
    single_agent_10x10_curve: Any
    tuning: dict[str, TuningRecord]


class CorrectionMetrics(TypedDict, total=False):
    base_5x5: Any
    curves: Any
    notebook_wall_s: float
    settings: dict[str, CorrectionSetting]
    tuning: dict[str, TuningRecord]


class CurriculumMetrics(TypedDict, total=False):
    bench: Any
    c8: Any
    dqn_final_exact: Any
    dqn_policy: PolicyScore
    levels: Any
    policy: PolicyScore
    ppo: Any
    tuning: dict[str, dict[str, TuningRecord]]
    """C8's two arms, each tuned by the same protocol: ``{"C8": {"curriculum": ..., "plain":
    ...}}``."""
    upper_bound: UpperBound


class GAMetrics(TypedDict, total=False):
    assignment: dict[str, dict[str, MethodScore]]
    assignment_exact_policy: Any
    critic: CriticTracking
    decision_latency_ms: Any
    ga_10_agents: Any
    ga_paired_gains: Any
    t14_counts: Any


class ScalingMetrics(TypedDict, total=False):
    continuous_operation: list[ContinuousRow]
    dask_same_numbers: Any
    dispatch_drones: int
    fleet_seeds: int
    fleet_size: list[FleetRow]
    least_risk: Any
    notebook_wall_s: float
    state_spaces: Any
    stranded_frontier: list[FrontierRow]
    training_costs: list[TrainingCost]
    tuning: dict[str, TuningRecord]


class BenchmarkMetrics(TypedDict, total=False):
    leaderboard: list[LeaderboardRow]
    notebook_wall_s: float
    suites: Any


NOTEBOOK_METRICS: dict[str, type] = {
    "01_mdp": MDPMetrics,
    "02_dqn": DQNMetrics,
    "03_per": PERMetrics,
    "04_correction": CorrectionMetrics,
    "05_curriculum": CurriculumMetrics,
    "06_ga": GAMetrics,
    "07_scaling": ScalingMetrics,
    "08_benchmark": BenchmarkMetrics,
}
"""Each notebook's metrics; a notebook not listed here (a user's own) records free-form ones."""


# ------------------------------------------------------------------------------ checking
class SchemaError(ValueError):
    """A metric that does not fit the schema; the message names the metric and the key."""


def _hints(typed_dict: type) -> dict[str, Any]:
    return typing.get_type_hints(typed_dict)


def _is_typed_dict(kind) -> bool:
    return isinstance(kind, type) and issubclass(kind, dict) and hasattr(kind, "__required_keys__")


def _describe(kind) -> str:
    return getattr(kind, "__name__", None) or str(kind).replace("typing.", "")


def check_value(value, kind, where: str) -> None:
    """Raise SchemaError naming ``where`` (a key path) unless ``value`` fits ``kind``."""
    if kind is Any:
        return
    origin = typing.get_origin(kind)
    if origin in (typing.Union, types.UnionType):
        for option in typing.get_args(kind):
            try:
                check_value(value, option, where)
                return
            except SchemaError:
                continue
        raise SchemaError(f"{where} must be {_describe(kind)}, got {type(value).__name__}")
    if kind is type(None):
        if value is not None:
            raise SchemaError(f"{where} must be None, got {type(value).__name__}")
        return
    if _is_typed_dict(kind):
        if not isinstance(value, dict):
            raise SchemaError(
                f"{where} must be a dict ({kind.__name__}), got {type(value).__name__}"
            )
        hints = _hints(kind)
        missing = sorted(k for k in kind.__required_keys__ if k not in value)
        if missing:
            raise SchemaError(f"{where} lacks {missing} ({kind.__name__})")
        for key, sub in hints.items():
            if key in value:
                check_value(value[key], sub, f"{where}.{key}")
        return
    if origin is list:
        if not isinstance(value, list):
            raise SchemaError(f"{where} must be a list, got {type(value).__name__}")
        (item,) = typing.get_args(kind) or (Any,)
        for i, entry in enumerate(value):
            check_value(entry, item, f"{where}[{i}]")
        return
    if origin is dict:
        if not isinstance(value, dict):
            raise SchemaError(f"{where} must be a dict, got {type(value).__name__}")
        _, item = typing.get_args(kind) or (str, Any)
        for key, entry in value.items():
            check_value(entry, item, f"{where}.{key}")
        return
    if kind is list or kind is dict:
        if not isinstance(value, kind):
            raise SchemaError(f"{where} must be a {kind.__name__}, got {type(value).__name__}")
        return
    if kind is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
    elif kind is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    else:
        ok = isinstance(value, kind)
    if not ok:
        raise SchemaError(f"{where} must be {_describe(kind)}, got {value!r}")


def check_metric(notebook: str, name: str, value) -> None:
    """Check one metric of ``notebook`` (a JSON-able value, as ``StudyRun.metric`` stores it):
    its name must be one the notebook declares, and its value must fit the declared type."""
    schema = NOTEBOOK_METRICS.get(notebook)
    if schema is None:
        return
    hints = _hints(schema)
    if name not in hints:
        raise SchemaError(
            f"notebook {notebook} declares no metric {name!r}; its metrics are "
            f"{sorted(hints)} (dronelib.study.schema.{schema.__name__})"
        )
    check_value(value, hints[name], f"metrics.{name}")


def check_metrics(notebook: str, metrics: dict) -> None:
    """Check every metric of a results file of ``notebook``."""
    for name, value in metrics.items():
        check_metric(notebook, name, value)
