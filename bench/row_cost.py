"""Time per training step of each row of an ablation table, all rows stepped in turn in ONE process.

    .venv/bin/python bench/row_cost.py --table thin --data data/room [--rows "ROW1;ROW2"] [--recipe cpu]
        [--iters 20] [--warmup 3]

Each row is built as `casa ablate` trains it (its method, the recipe, its flags), seeded 0, and every
casa-sdf row runs at tau = 1 from its first step (CALADT's gate open, SAUA's schedule at its end), so
that every mechanism a row turns on pays its full cost; the rows are stepped in turn on the same seeded
batches, so the machine's noise hits them alike (the `s/step` column of the tables is wall time of
trainings that shared the machine, not this). The data needs the SAUA caches when a row reads them
(`casa precompute`). Printed per row: mean and median s/it after warm-up and the ratio of means to the
table's first selected row; the last line is ``ratio_<row slug>=X ...``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from casa_plugin.experiments.benchmarks import add_timing_arguments, interleaved_steps, machine, room_data


def build(row: dict, recipe: str, data: Path, device: str):
    from casa_plugin.experiments.stages import build_config, trainer_argv
    from casa_plugin.ns.harness import Harness

    argv = trainer_argv(row["method"], recipe, data, Path(tempfile.mkdtemp()), "bench", "run",
                        list(row["argv"]) + ["--machine.device-type", device])
    harness = Harness(build_config(row["method"], argv), device=device, seed=0)
    model = harness.pipeline.model
    if hasattr(model, "set_total_steps"):
        model.set_total_steps(1)  # tau = 1 from step 1 on
    return harness


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_timing_arguments(parser, configs="cpu")
    parser.add_argument("--table", required=True, help="an ablation table (configs/ablation/TABLE.toml)")
    parser.add_argument("--rows", default=None, help="';'-separated row names (default: every row of the table)")
    parser.add_argument("--recipe", default="cpu")
    args = parser.parse_args()
    import torch

    from casa_plugin.experiments.ablation_tables import load_table, row_slug

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    table = load_table(args.table)
    rows = table["rows"]
    if args.rows:
        wanted = [name.strip() for name in args.rows.split(";") if name.strip()]
        unknown = [name for name in wanted if name not in {r["name"] for r in rows}]
        if unknown:
            parser.error(f"no row {unknown} in table {args.table!r}; rows: {', '.join(r['name'] for r in rows)}")
        rows = [r for r in rows if r["name"] in wanted]
    data = room_data(args.data)
    print(f"machine: {machine()}  device: {device}  torch threads: {torch.get_num_threads()}  table {args.table}, "
          f"recipe {args.recipe}, data {data.name}")
    harnesses = {row["name"]: build(row, args.recipe, data, device) for row in rows}
    times, _ = interleaved_steps(harnesses, args.iters, args.warmup, device)
    reference = statistics.fmean(times[rows[0]["name"]])
    for name, t in times.items():
        print(f"{name:45s} {statistics.fmean(t):.4f} s/it (median {statistics.median(t):.4f})  "
              f"x{statistics.fmean(t) / reference:.3f}", flush=True)
    print(" ".join(f"ratio_{row_slug(name)}={statistics.fmean(t) / reference:.3f}" for name, t in times.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
