"""Seconds per iteration and peak memory of casa-monosdf: the baseline of every overhead goal.

    .venv/bin/python bench/iteration_cost.py [--data DIR] [--iters 10] [--warmup 3] [--device cpu|cuda]

Configurations (each in its own subprocess, so peak memory is its own):
  cpu            the `cpu` recipe (configs/cpu.toml) as is
  paper-128rays  the paper architecture (8x256 MLP, 4x256 colour MLP, 64+64 samples) with 128 rays
  paper          the paper recipe as is (1024 rays: the GPU check; not in the default set)
Per configuration: median (and IQR) of >= 10 iterations after warm-up, measured with the
same step as nerfstudio's trainer (casa_plugin.ns.harness), and peak memory: CUDA
max_memory_allocated on a GPU; on CPU the growth of the process's peak RSS over its RSS
after setup (what training adds on top of the loaded libraries and data).
Without --data, the `room` synthetic scene (seed 0) is generated into a temporary folder.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from benchutil import machine, room_data, rss_mb, timed_step  # noqa: E402

CONFIGS = {
    "cpu": ("cpu", []),
    "paper": ("paper", []),
    "paper-128rays": ("paper", ["--pipeline.datamanager.train-num-rays-per-batch", "128"]),
}


def measure(name: str, data: str, iters: int, warmup: int, device: str) -> dict:
    import torch

    from casa_plugin.cli.train import build_config, trainer_argv
    from casa_plugin.ns.harness import Harness

    recipe, flags = CONFIGS[name]
    argv = trainer_argv("casa-monosdf", recipe, Path(data), Path(tempfile.mkdtemp()), "bench", "run",
                        flags + ["--machine.device-type", device])
    config = build_config("casa-monosdf", argv)
    harness = Harness(config, device=device, seed=0)
    rss_setup = rss_mb()
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    times = []
    for step in range(warmup + iters):
        elapsed = timed_step(harness, step, device)
        if step >= warmup:
            times.append(elapsed)
    peak_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    quart = statistics.quantiles(times, n=4)
    result = {"config": name, "recipe": recipe, "extra_flags": flags, "iters": iters, "warmup": warmup,
              "median_s_per_it": statistics.median(times), "iqr_s": [quart[0], quart[2]],
              "rays_per_batch": config.pipeline.datamanager.train_num_rays_per_batch, "device": device,
              "torch_threads": torch.get_num_threads()}
    if device == "cuda":
        result["peak_mem_mb"] = torch.cuda.max_memory_allocated() / 2**20
        result["gpu"] = torch.cuda.get_device_name()
    else:
        result["peak_mem_mb"] = peak_rss - rss_setup
        result["peak_rss_mb"] = peak_rss
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path)
    parser.add_argument("--iters", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--device", default=None)
    parser.add_argument("--configs", default="cpu,paper-128rays", help=f"comma-separated, of {', '.join(CONFIGS)}")
    parser.add_argument("--json", type=Path, help="also write the results here")
    parser.add_argument("--_one", help=argparse.SUPPRESS)
    args = parser.parse_args()
    device = args.device or ("cuda" if __import__("torch").cuda.is_available() else "cpu")
    if args._one:
        print("RESULT " + json.dumps(measure(args._one, str(args.data), args.iters, args.warmup, device)))
        return 0
    if args.iters < 10:
        parser.error("--iters must be >= 10 (median of at least 10 iterations)")
    data = room_data(args.data)
    print(f"machine: {machine()}  device: {device}")
    results = []
    for name in args.configs.split(","):
        cmd = [sys.executable, __file__, "--_one", name, "--data", str(data), "--iters", str(args.iters),
               "--warmup", str(args.warmup), "--device", device]
        out = subprocess.run(cmd, capture_output=True, text=True)
        lines = [l for l in out.stdout.splitlines() if l.startswith("RESULT ")]
        if out.returncode != 0 or not lines:
            print(f"{name}: FAILED\n{out.stderr[-2000:]}")
            return 1
        res = json.loads(lines[-1][len("RESULT "):])
        results.append(res)
        print(f"{name:14s} rays={res['rays_per_batch']:5d}  median {res['median_s_per_it']:.3f} s/it "
              f"(IQR {res['iqr_s'][0]:.3f}-{res['iqr_s'][1]:.3f})  peak mem +{res['peak_mem_mb']:.0f} MB", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"machine": machine(), "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
