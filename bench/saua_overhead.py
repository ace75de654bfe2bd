"""SAUA's online cost: casa-sdf with SAUA annealing (lambda_H = 0) vs casa-monosdf, identical config.

    .venv/bin/python bench/saua_overhead.py [--data DIR] [--iters 20] [--warmup 3] [--configs cpu]

Both are built in ONE process and stepped alternately on the same batches (same seeds); the
ratio is of the medians of >= 20 iterations after warm-up. The uncertainty maps are looked up
per ray from the caches (made with `casa precompute --kappa synthetic` when missing). The last
line is ``time_ratio=X``. Goal: <= 1.01.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

from casa_plugin.experiments.benchmarks import add_timing_arguments, interleaved_steps, machine, room_data
from iteration_cost import CONFIGS  # a sibling script: bench/ is the script's folder on sys.path


def build(method: str, config_name: str, data: Path, device: str):
    from casa_plugin.experiments.stages import build_config, trainer_argv
    from casa_plugin.ns.harness import Harness

    recipe, flags = CONFIGS[config_name]
    if method == "casa-sdf":  # isolate SAUA: CALADT off
        flags = flags + ["--pipeline.model.saua.schedule", "annealing", "--pipeline.model.caladt.lambda-h", "0.0",
                         "--pipeline.datamanager.uncertainty", "on"]
    argv = trainer_argv(method, recipe, data, Path(tempfile.mkdtemp()), "bench", method,
                        flags + ["--machine.device-type", device])
    return Harness(build_config(method, argv), device=device, seed=0)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_timing_arguments(parser, configs="cpu")
    args = parser.parse_args()
    if args.iters < 20:
        parser.error("--iters must be >= 20")
    import torch

    from casa_plugin.experiments.ablation import ensure_uncertainty

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    data = room_data(args.data)
    ensure_uncertainty(data, Path(tempfile.mkdtemp()) / "precompute_log.txt")
    print(f"machine: {machine()}  device: {device}")
    line = ""
    for name in args.configs.split(","):
        base, full = build("casa-monosdf", name, data, device), build("casa-sdf", name, data, device)
        times, _ = interleaved_steps({"base": base, "full": full}, args.iters, args.warmup, device)
        assert getattr(full.pipeline.model, "last_prior_weights", None) is not None  # SAUA really ran
        med = {k: statistics.median(v) for k, v in times.items()}
        ratio = med["full"] / med["base"]
        print(f"{name:14s} base {med['base']:.3f} s/it  SAUA {med['full']:.3f} s/it  time x{ratio:.3f}  "
              f"({args.iters} interleaved iterations after {args.warmup} warm-up)", flush=True)
        line = f"time_ratio={ratio:.3f}"
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
