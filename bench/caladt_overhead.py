"""CALADT's online cost: casa-sdf with the gate fully open vs casa-monosdf, identical config.

    .venv/bin/python bench/caladt_overhead.py [--data DIR] [--iters 20] [--warmup 3] [--configs cpu,paper-128rays]
        [--xi-points lattice]   (default: the training default, the lattice; e.g. per-sample,per-ray,lattice)

The goal: time and memory ratios <= 1.05 for the default xi evaluation, measured with
``--configs cpu --iters 1000`` (two refresh periods of the lattice).

Where the gate opens: in training it opens at tau_0 (0.3 of the steps), on a field trained that far,
whose near-surface band |f| < 5 cm is a thin shell. ``--pretrain-steps N`` (default: tau_0 x the
recipe's steps, 750 for `cpu`) first trains both methods N steps with the gate closed (casa-sdf is then
casa-monosdf bit for bit: the same field on both sides), untimed, and then opens it; ``--pretrain-steps 0``
opens it on the untrained field, whose band covers most of the scene box (the worst case: the lattice's
first refresh period computes nearly every corner). The time ratio is also printed per refresh period.

Time: both methods are built in ONE process and stepped alternately (base, full, base, full,
...) on the same batches (same seeds), so machine noise hits both alike; the time ratio is of the
MEANS of >= 20 iterations after warm-up (a mean, so that the periodic refresh of the `lattice`
mode is paid in full: run it over several refresh periods, e.g. --iters 300); medians are printed
too. Memory: on CUDA, the peak allocated memory of each
method's steps (reset between them); on CPU each method runs in its own subprocess and the
growth of its peak RSS over its RSS after setup is compared. The last line is
``time_ratio=X memory_ratio=Y`` for the last configuration measured.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Optional

from casa_plugin.experiments.benchmarks import add_timing_arguments, interleaved_steps, machine, room_data, rss_mb
from iteration_cost import CONFIGS  # a sibling script: bench/ is the script's folder on sys.path


def build(method: str, config_name: str, data: Path, device: str, extra=()):
    from casa_plugin.experiments.stages import build_config, trainer_argv
    from casa_plugin.ns.harness import Harness

    recipe, flags = CONFIGS[config_name]
    if method == "casa-sdf":  # isolate CALADT: SAUA's static weight (w = 1) needs no caches
        flags = flags + ["--pipeline.model.saua.schedule", "uniform"] + list(extra)
    argv = trainer_argv(method, recipe, data, Path(tempfile.mkdtemp()), "bench", method,
                        flags + ["--machine.device-type", device])
    harness = Harness(build_config(method, argv), device=device, seed=0)
    if method == "casa-sdf":
        harness.pipeline.model.set_total_steps(1)  # tau = 1 from step 1 on: gate fully open
    return harness


def pretrain(base, full, steps: int) -> None:
    """Train both harnesses ``steps`` steps with casa-sdf's gate closed (tau ~ 0: casa-monosdf's path bit for bit),
    on the same seeded batches, untimed; then open the gate (tau = 1)."""
    from casa_plugin.ns.harness import seed_everything

    model = full.pipeline.model
    model.set_total_steps(10 ** 12)
    for step in range(1, steps + 1):
        for harness in (base, full):
            seed_everything(step)
            harness.step(step)
    assert model.field.gate == 0.0 or steps == 0
    model.set_total_steps(1)


LATTICE_FLAGS: list = []  # --lattice-resolution / --lattice-refresh, forwarded to casa-sdf


def interleaved(config_name: str, data: Path, iters: int, warmup: int, device: str, xi_points: str,
                pretrain_steps: Optional[int] = 0) -> dict:
    """The interleaved timing; ``pretrain_steps`` None = tau_0 x the configuration's max-num-iterations."""
    from casa_plugin.core.caladt import TAU_0

    base = build("casa-monosdf", config_name, data, device)
    full = build("casa-sdf", config_name, data, device, ["--pipeline.model.caladt.xi-points", xi_points] + LATTICE_FLAGS)
    if pretrain_steps is None:
        pretrain_steps = int(TAU_0 * full.config.max_num_iterations)
    pretrain(base, full, pretrain_steps)
    first = pretrain_steps + 1
    times, peaks = interleaved_steps({"base": base, "full": full}, iters, warmup, device, first_step=first)
    assert full.pipeline.model.field.gate == 1.0
    med = {k: statistics.median(v) for k, v in times.items()}
    mean = {k: statistics.fmean(v) for k, v in times.items()}
    lattice = full.pipeline.model.field.xi_lattice
    periods = {}
    if lattice is not None:  # the time ratio of each refresh period the timed steps touched
        steps = range(first + warmup, first + warmup + iters)
        for period in sorted({s // lattice.refresh_every for s in steps}):
            idx = [i for i, s in enumerate(steps) if s // lattice.refresh_every == period]
            periods[f"{period * lattice.refresh_every}-{(period + 1) * lattice.refresh_every - 1} ({len(idx)} steps)"] = (
                sum(times["full"][i] for i in idx) / sum(times["base"][i] for i in idx))
    return {"config": config_name, "median_s": med, "mean_s": mean, "time_ratio": mean["full"] / mean["base"],
            "median_ratio": med["full"] / med["base"], "peak_mb": peaks, "period_ratios": periods,
            "pretrain_steps": pretrain_steps,
            "lattice_corners": len(lattice) if lattice is not None else None,
            "lattice_exact_evaluations": lattice.exact_evaluations if lattice is not None else None}


def memory_subprocess(method: str, config_name: str, data: Path, iters: int, device: str, xi_points: str) -> float:
    extra = ["--pipeline.model.caladt.xi-points", xi_points] + LATTICE_FLAGS if method == "casa-sdf" else []
    harness = build(method, config_name, data, device, extra)
    rss0 = rss_mb()
    for step in range(1, iters + 1):
        harness.step(step)
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - rss0


def _lattice_argv(args) -> list:
    out = []
    if args.lattice_resolution is not None:
        out += ["--lattice-resolution", str(args.lattice_resolution)]
    if args.lattice_refresh is not None:
        out += ["--lattice-refresh", str(args.lattice_refresh)]
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_timing_arguments(parser, configs="cpu,paper-128rays")
    parser.add_argument("--xi-points", default=None,
                        help="CALADT xi evaluation modes to measure, e.g. per-sample,per-ray,lattice (default: the "
                             "training default, lattice); the last line reports the last one")
    parser.add_argument("--memory-iters", type=int, default=8, help="CPU memory: steps per method (default 8)")
    parser.add_argument("--lattice-resolution", type=int, default=None, help="xi lattice cells per axis")
    parser.add_argument("--lattice-refresh", type=int, default=None, help="xi lattice refresh period (steps)")
    parser.add_argument("--pretrain-steps", type=int, default=None,
                        help="train both methods this many steps with the gate closed before timing (default: tau_0 x "
                             "the recipe's steps, where training opens it; 0: the gate opens on the untrained field)")
    parser.add_argument("--_memory", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    import torch

    from casa_plugin.ns.caladt import CaladtConfig

    default = CaladtConfig()
    args.xi_points = args.xi_points or default.xi_points
    refresh = args.lattice_refresh or default.lattice_refresh
    if "lattice" in args.xi_points.split(",") and args.iters < 2 * refresh and not args._memory:
        print(f"note: {args.iters} iterations are less than two lattice refresh periods ({refresh} steps): the "
              f"lattice's time ratio includes its fill-up, not only its amortised cost (use --iters {2 * refresh})")
    for flag, value in (("lattice-resolution", args.lattice_resolution), ("lattice-refresh", args.lattice_refresh)):
        if value is not None:
            LATTICE_FLAGS.extend([f"--pipeline.model.caladt.{flag}", str(value)])

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if args._memory:
        method, name, xi_points = args._memory
        print("RESULT " + json.dumps(memory_subprocess(method, name, args.data, args.memory_iters, device, xi_points)))
        return 0
    if args.iters < 20:
        parser.error("--iters must be >= 20")
    data = room_data(args.data)
    print(f"machine: {machine()}  device: {device}" + (f" ({torch.cuda.get_device_name()})" if device == "cuda" else ""))
    line = ""
    for name in args.configs.split(","):
        for xi_points in args.xi_points.split(","):
            res = interleaved(name, data, args.iters, args.warmup, device, xi_points, args.pretrain_steps)
            pre = res["pretrain_steps"]
            if device == "cuda":
                mem = {k: res["peak_mb"][k] for k in ("base", "full")}
            else:
                mem = {}
                for key, method in (("base", "casa-monosdf"), ("full", "casa-sdf")):
                    out = subprocess.run([sys.executable, __file__, "--_memory", method, name, xi_points,
                                          "--data", str(data), "--device", device, "--memory-iters",
                                          str(args.memory_iters)] + _lattice_argv(args),
                                         capture_output=True, text=True)
                    lines = [l for l in out.stdout.splitlines() if l.startswith("RESULT ")]
                    if out.returncode != 0 or not lines:
                        print(out.stderr[-2000:])
                        return 1
                    mem[key] = json.loads(lines[-1][7:])
            mem_ratio = mem["full"] / max(mem["base"], 1e-9)
            print(f"{name:14s} xi {xi_points:10s} base {res['mean_s']['base']:.3f} s/it  full "
                  f"{res['mean_s']['full']:.3f} s/it (means; medians x{res['median_ratio']:.3f})  time "
                  f"x{res['time_ratio']:.3f}  peak mem base {mem['base']:.0f} MB "
                  f"full {mem['full']:.0f} MB x{mem_ratio:.3f}  ({args.iters} interleaved iterations after "
                  f"{args.warmup} warm-up)" + (f", lattice {res['lattice_corners']} corners now, "
                                               f"{res['lattice_exact_evaluations']} computed in all"
                                               if res["lattice_corners"] is not None else "")
                  + f"; gate opened after {pre} untimed steps", flush=True)
            if res["period_ratios"]:
                print("  time ratio per refresh period: " + ", ".join(
                    f"steps {k} x{v:.3f}" for k, v in res["period_ratios"].items()), flush=True)
            line = f"time_ratio={res['time_ratio']:.3f} memory_ratio={mem_ratio:.3f}"
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
