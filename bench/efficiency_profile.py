"""The paper's efficiency profile (Fig. efficiency): module-level cost and F-score vs iterations.

    .venv/bin/python bench/efficiency_profile.py --data DIR [--iters 20] [--train-steps 1000] [--eval-every 250] --output OUT

(a) per-iteration time of Baseline, +SAUA, +CALADT, Full (the components-table rows,
    configs/ablation/components.toml, cpu recipe), stepped round-robin in ONE process on the
    same batches, median of >= 20 iterations after warm-up, CALADT's gate held open; peak
    memory (CUDA: max allocated per variant; CPU: peak-RSS growth of a subprocess per variant);
(b) F-score (ScanNet protocol, frustum-depth culling, 5 cm) against iterations for Baseline
    and Full, from meshes extracted every --eval-every steps of an in-process training run.
Writes OUT/efficiency_time.csv, OUT/efficiency_fscore.csv and OUT/efficiency_profile.png.
SAUA rows need the uncertainty caches (made with `casa precompute --kappa synthetic` for
casa synth data if missing).
"""

from __future__ import annotations

import argparse
import csv
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from casa_plugin.experiments.benchmarks import interleaved_steps, machine, rss_mb


def variant_harness(row: dict, data: Path, device: str, recipe: str = "cpu", extra=()):
    from casa_plugin.experiments.stages import build_config, trainer_argv
    from casa_plugin.ns.harness import Harness

    argv = trainer_argv(row["method"], recipe, data, Path(tempfile.mkdtemp()), "profile", "run",
                        row["argv"] + ["--machine.device-type", device] + list(extra))
    return Harness(build_config(row["method"], argv), device=device, seed=0)


def time_variants(rows, data: Path, iters: int, warmup: int, device: str):
    harnesses = {row["name"]: variant_harness(row, data, device) for row in rows}
    for h in harnesses.values():
        h.pipeline.model.set_total_steps(1)  # tau = 1: CALADT's gate open, SAUA at its end-of-training weights
    times, peaks = interleaved_steps(harnesses, iters, warmup, device)
    return {name: statistics.median(v) for name, v in times.items()}, peaks


def fscore_curve(row: dict, data: Path, steps: int, every: int, device: str, resolution: int):
    import numpy as np
    import trimesh

    from casa_plugin.experiments.stages import budget_flags
    from casa_plugin.ns.extraction import extract_run_mesh
    from casa_plugin.evaluation.culling import load_views
    from casa_plugin.evaluation.protocols import cull_mesh, scannet_protocol
    from casa_plugin.ns.run_reader import LoadedRun

    h = variant_harness(row, data, device, extra=budget_flags(steps))
    views, _ = load_views(data)
    gt = trimesh.load(data / "gt_mesh.ply", process=False)
    curve = []
    for step in range(steps):
        h.step(step)
        if (step + 1) % every == 0:
            run = LoadedRun(config=h.config, pipeline=h.pipeline, step=step, checkpoint=Path("-"),
                            max_num_iterations=steps)
            mesh = extract_run_mesh(run, resolution, verbose=False)
            vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
            if len(faces) == 0:
                curve.append((step + 1, 0.0))
                continue
            vertices, faces, _ = cull_mesh(vertices, faces, views, "frustum-depth")
            metrics = scannet_protocol(vertices, np.asarray(gt.vertices))[0] if len(vertices) else {"fscore": 0.0}
            curve.append((step + 1, float(metrics["fscore"])))
            print(f"  {row['name']}: step {step + 1}: F = {curve[-1][1]:.3f}", flush=True)
    return curve


def memory_of(row_name: str, data: Path, device: str) -> float:
    from casa_plugin.experiments.ablation_tables import load_table

    row = next(r for r in load_table("components")["rows"] if r["name"] == row_name)
    h = variant_harness(row, data, device)
    h.pipeline.model.set_total_steps(1)
    rss0 = rss_mb()
    for step in range(1, 9):
        h.step(step)
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - rss0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--train-steps", type=int, default=1000)
    parser.add_argument("--eval-every", type=int, default=250)
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--device", default=None)
    parser.add_argument("--output", type=Path, default=Path("efficiency"))
    parser.add_argument("--_memory", help=argparse.SUPPRESS)
    args = parser.parse_args()
    import torch

    from casa_plugin.experiments.ablation import ensure_uncertainty
    from casa_plugin.experiments.ablation_tables import load_table

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if args._memory:
        print("RESULT " + json.dumps(memory_of(args._memory, args.data, device)))
        return 0
    if args.iters < 20:
        parser.error("--iters must be >= 20")
    args.output.mkdir(parents=True, exist_ok=True)
    ensure_uncertainty(args.data, args.output / "setup_log.txt")
    rows = load_table("components")["rows"]
    print(f"machine: {machine()}  device: {device}")
    medians, peaks = time_variants(rows, args.data, args.iters, args.warmup, device)
    if device != "cuda":
        for row in rows:
            out = subprocess.run([sys.executable, __file__, "--_memory", row["name"], "--data", str(args.data),
                                  "--device", device], capture_output=True, text=True)
            lines = [l for l in out.stdout.splitlines() if l.startswith("RESULT ")]
            peaks[row["name"]] = json.loads(lines[-1][7:]) if lines else float("nan")
    base = medians["Baseline"]
    with (args.output / "efficiency_time.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["variant", "median_s_per_it", "time_ratio_vs_baseline", "peak_mem_mb", "mem_ratio_vs_baseline"])
        for row in rows:
            name = row["name"]
            writer.writerow([name, f"{medians[name]:.4f}", f"{medians[name] / base:.3f}", f"{peaks[name]:.0f}",
                             f"{peaks[name] / peaks['Baseline']:.3f}"])
            print(f"{name:10s} {medians[name]:.3f} s/it (x{medians[name] / base:.3f})  peak mem {peaks[name]:.0f} MB "
                  f"(x{peaks[name] / peaks['Baseline']:.3f})")
    curves = {row["name"]: fscore_curve(row, args.data, args.train_steps, args.eval_every, device, args.resolution)
              for row in rows if row["name"] in ("Baseline", "Full")}
    with (args.output / "efficiency_fscore.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["variant", "iteration", "fscore"])
        for name, curve in curves.items():
            for it, f in curve:
                writer.writerow([name, it, f"{f:.4f}"])

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    for name, curve in curves.items():
        ax1.plot([c[0] for c in curve], [c[1] for c in curve], marker="o", label=name)
    ax1.set_xlabel("iteration")
    ax1.set_ylabel("F-score (5 cm)")
    ax1.set_title("(a) F-score vs iterations")
    ax1.legend()
    names = [row["name"] for row in rows]
    ax2.bar(names, [medians[n] / base for n in names], color="tab:blue")
    ax2.set_ylabel("time per iteration / Baseline")
    ax3 = ax2.twinx()
    ax3.plot(names, [peaks[n] for n in names], color="tab:red", marker="s")
    ax3.set_ylabel("peak memory (MB)", color="tab:red")
    ax2.set_title("(b) per-iteration overhead")
    fig.suptitle(f"{args.data.name}, cpu recipe, {device}: {machine()}", fontsize=8)
    fig.tight_layout()
    fig.savefig(args.output / "efficiency_profile.png", dpi=120)
    print(f"wrote {args.output}/efficiency_time.csv, efficiency_fscore.csv, efficiency_profile.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
