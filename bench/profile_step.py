"""Where one training step of a recipe spends its time: torch.profiler's top operators.

    .venv/bin/python bench/profile_step.py [--data DIR] [--recipe cpu] [--method casa-monosdf] [--steps 5] [--top 10]

Runs ``--warmup`` steps, then profiles ``--steps`` steps of the same per-step code as nerfstudio's
trainer (casa_plugin.ns.harness) and prints the operators with the largest self CPU time (total
over the profiled steps, and per step), plus the Python-level stages (record_function ranges)
of the model. Without --data, the `room` synthetic scene (seed 0) is generated.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path



def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path)
    parser.add_argument("--recipe", default="cpu")
    parser.add_argument("--method", default="casa-monosdf")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--top", type=int, default=10)
    parser.add_argument("--flags", default="", help="extra ns-train flags, space-separated")
    args = parser.parse_args()
    import torch
    from torch.profiler import ProfilerActivity, profile

    from casa_plugin.experiments.benchmarks import machine, room_data
    from casa_plugin.experiments.stages import build_config, trainer_argv
    from casa_plugin.ns.harness import Harness, seed_everything

    data = room_data(args.data)
    flags = args.flags.split() + (["--pipeline.model.saua.schedule", "uniform"] if args.method == "casa-sdf" else [])
    config = build_config(args.method, trainer_argv(args.method, args.recipe, data, Path(tempfile.mkdtemp()), "p",
                                                    "run", flags))
    harness = Harness(config, device="cpu", seed=0)
    for step in range(args.warmup):
        seed_everything(step)
        harness.step(step)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for step in range(args.warmup, args.warmup + args.steps):
            seed_everything(step)
            harness.step(step)
    print(f"machine: {machine()}")
    print(f"{args.method}, recipe {args.recipe}, {args.steps} profiled steps after {args.warmup} warm-up")
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in events)
    print(f"total self CPU time {total / 1e3 / args.steps:.1f} ms per step")
    print(f"{'operator':45s} {'calls/step':>10s} {'ms/step':>9s} {'share':>7s}")
    for e in events[:args.top]:
        print(f"{e.key[:45]:45s} {e.count / args.steps:10.1f} {e.self_cpu_time_total / 1e3 / args.steps:9.2f} "
              f"{100 * e.self_cpu_time_total / total:6.1f}%")
    return 0


if __name__ == "__main__":
    sys.exit(main())
