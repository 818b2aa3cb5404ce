"""The benchmark's command line: ``python -m dronelib.benchmark {list, score, export}``.

- ``list``: every published suite, its task count and content hash.
- ``score --suite S --policy PATH [--algo A] [--obs KIND] [--first N] [--out FILE]``: the exact
  report of a dronelib network file (``.pt``) or an SB3 / sb3-contrib ``.zip`` (``--algo`` one
  of ``ALGOS``) on suite S (on its first N tasks only: a quick look), printed, and written as
  JSON to ``--out`` (never over an existing file unless ``--force``).
- ``export --suite S --out DIR``: the suite with its optima as ``DIR/S.npz`` and ``DIR/S.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dronelib.benchmark.scoring import ALGOS, score
from dronelib.benchmark.suites import SUITES, export_suite
from dronelib.common.io import atomic_write
from dronelib.env.encoders import OBS_KINDS


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dronelib.benchmark", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="the published suites")
    p_score = sub.add_parser("score", help="score a saved policy exactly")
    p_score.add_argument("--suite", required=True, choices=sorted(SUITES))
    p_score.add_argument("--policy", required=True, type=Path, help="a .pt or an SB3 .zip")
    p_score.add_argument("--algo", choices=ALGOS, help="the .zip model's algorithm")
    p_score.add_argument(
        "--obs", choices=OBS_KINDS, help="the observation it reads (a .pt file says its own)"
    )
    p_score.add_argument("--first", type=int, help="score only the suite's first N tasks")
    p_score.add_argument("--out", type=Path, help="write the JSON report here")
    p_score.add_argument("--force", action="store_true", help="replace an existing --out")
    p_export = sub.add_parser("export", help="write a suite and its optima to .npz and .json")
    p_export.add_argument("--suite", required=True, choices=sorted(SUITES))
    p_export.add_argument("--out", required=True, type=Path, help="a directory")
    args = parser.parse_args(argv)

    if args.command == "list":
        for name, s in SUITES.items():
            print(f"{name:<20} {s.n_tasks:>6} tasks  {s.content_hash()[:16]}  {s.description}")
        return 0
    if args.command == "export":
        for path in export_suite(args.suite, args.out):
            print(path)
        return 0
    if args.out is not None and args.out.exists() and not args.force:
        parser.error(f"--out: {args.out} exists (pass --force to replace it)")
    try:
        report = score(args.policy, args.suite, obs=args.obs, algo=args.algo, first=args.first)
    except (FileNotFoundError, ValueError, TypeError, ImportError) as error:
        parser.error(str(error))
    lo, hi = report["regret_ci95"]
    print(
        f"{args.policy} on {report['suite']} ({report['n_tasks']} tasks, exact): "
        f"{report['ratio_to_optimum']:.4f} of the optimum, regret per task "
        f"{report['regret_mean']:.4f} [{lo:.4f}, {hi:.4f}], normalized score "
        f"{report['normalized_score']:.4f}, success {report['success_rate']:.4f} "
        f"(optimal {report['optimal_success_rate']:.4f})"
    )
    if args.out is not None:
        atomic_write(args.out, lambda f: f.write(json.dumps(report, indent=1) + "\n"))
        print(f"report: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
