"""Notebook 04's 5-drone and oracle settings at the full profile (the default L2 coefficient,
``learn.correction.DELTA_L2``), each final network also
scored under trust-region margins 0.01 and 0.03 on the same tasks and draws: what the margin does
where the 5x5 tuning task cannot show it. Prints one line per setting and seed.

Run: ``python benchmarks/correction_margins.py .`` (the repo root, for the committed bases; about
15 min on 2 cores). Not part of ``make bench``: it is evidence for the margin's protocol.
"""

import sys

import torch

from dronelib.learn.correction import DELTA_L2, margin_key
from dronelib.study.correction import run_any, settings
from dronelib.study.profiles import sizes
from dronelib.study.sweeps import run_sweep


def main():
    out_dir = sys.argv[1]
    torch.set_num_threads(1)
    S = sizes("04_correction", "full")
    keys = ("10x10_n5_oracle", "5x5_n4_oracle", "10x10_n5")
    found = {s.key: s for s in settings(S, out_dir, out_dir, DELTA_L2)}
    runs = [found[k].run for k in keys]
    runs = [
        type(r)(r.correction.with_(margins=(0.0, 0.01, 0.03)), r.base, r.base_kind) for r in runs
    ]
    rows = run_sweep(runs, [0, 1, 2], run_any)
    for i, key in enumerate(keys):
        group = [r for r in rows if r["config_index"] == i]
        for r in group:
            assert r["status"] == "ok", r.get("error")
            start = r["log"][0]["ratio_to_optimum"]
            exact = r["decomposition"]["exact_ratio_to_optimum"]
            gains = {m: r["final"][margin_key(m)] - start for m in (0.0, 0.01, 0.03)}
            print(
                key,
                "seed",
                r["seed"],
                "exact decomposition",
                round(exact, 4),
                " ".join(
                    f"margin {m:g}: gain {g:+.4f} corrected {exact + g:.4f}"
                    for m, g in gains.items()
                ),
                f"train {r['wall_s']:.0f} s",
                flush=True,
            )


if __name__ == "__main__":
    main()
