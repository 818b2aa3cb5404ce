"""Score any single-drone policy exactly against published task suites.

No rollouts: a policy that is a function of the observation is tabulated over every state of
the suite's tasks and evaluated by backward induction, so each task's regret (the exact
optimum minus the policy's exact expected return) carries no sampling noise.

- ``SUITES``, ``suite(name)``: the published suites (``suites``), each with its tasks, their
  exact optima and a content hash; ``export_suite`` writes one to ``.npz`` and ``.json``.
- ``score(policy, suite)``: the report (``scoring``) for a dronelib network, any
  ``torch.nn.Module`` of a documented observation, a callable ``(obs, mask) -> actions``, or a
  Stable-Baselines3 / sb3-contrib model.
- ``python -m dronelib.benchmark score --suite delivery-10x10-v1 --policy model.zip --algo dqn
  --obs relative --out report.json``; ``list``; ``export``.
"""

from dronelib.benchmark.scoring import ALGOS, as_actor, score
from dronelib.benchmark.suites import (
    BENCHMARK_VERSION,
    PUBLISHED_HASHES,
    SUITES,
    Suite,
    export_suite,
    suite,
)

__all__ = [
    "ALGOS",
    "BENCHMARK_VERSION",
    "PUBLISHED_HASHES",
    "SUITES",
    "Suite",
    "as_actor",
    "export_suite",
    "score",
    "suite",
]
