"""The paper's ablation tables as data (``configs/ablation/*.toml``) and their runner.

A table file lists rows; a row is a method plus a flag set over that method's defaults (never
a code path). ``run_table`` trains every row for every seed (``casa train`` in a subprocess, so
a crash fails that row only), extracts its mesh, evaluates it (``casa eval``, ScanNet protocol,
frustum-depth culling, region-aware F-scores from ``casa regions fit`` on the GT), and writes
``OUT/<table>.md`` / ``.csv`` with the paper's columns as mean and spread over seeds, the
exact commands and the machine. Finished rows are skipped on a rerun; failed ones are retried
and, if they fail again, reported as failed.
"""

from __future__ import annotations

import csv
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Dict, List, Optional, Sequence

from casa_plugin.recipes import _format, recipes_dir

TABLES = ("components", "schedules", "sources", "signal")
METRIC_LABELS = {"acc": "Acc ↓", "comp": "Comp ↓", "prec": "Prec ↑", "recall": "Recall ↑", "fscore": "F-score ↑"}
REGIONS = ("planar", "transitional", "high_frequency")


def load_table(name: str) -> Dict:
    path = recipes_dir() / "ablation" / f"{name}.toml"
    if not path.is_file():
        raise KeyError(f"unknown ablation table '{name}'; available: {', '.join(TABLES)}")
    with path.open("rb") as handle:
        table = tomllib.load(handle)
    for row in table["rows"]:
        row["argv"] = [item for key, value in row["flags"].items() for item in (f"--{key}", _format(value))]
    return table


def row_slug(name: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in name.lower()).strip("-").replace("--", "-")


def _casa(*args: str) -> List[str]:
    return [sys.executable, "-m", "casa_plugin.cli", *args]


def _run(cmd: List[str], log: Path) -> int:
    with log.open("a") as handle:
        handle.write(f"\n$ {shlex.join(cmd)}\n")
        handle.flush()
        return subprocess.run(cmd, stdout=handle, stderr=subprocess.STDOUT).returncode


def ensure_uncertainty(data: Path, log: Path) -> None:
    """SAUA rows need the caches; for datasets with simulated kappa (casa synth) make them here."""
    if (data / "casa_uncertainty" / "manifest.json").is_file():
        return
    meta = json.loads((data / "meta_data.json").read_text())
    if not all("kappa_path" in f for f in meta["frames"]):
        raise RuntimeError(f"{data} has no SAUA caches: run `casa precompute --data {data} --kappa angmf "
                           "--angmf-checkpoint scannet.pt` first")
    if _run(_casa("precompute", "--data", str(data), "--kappa", "synthetic"), log) != 0:
        raise RuntimeError(f"casa precompute failed on {data}; see {log}")


def run_row(table: str, row: Dict, seed: int, data: Path, out: Path, recipe: str, iterations: Optional[int],
            resolution: int, thresholds: Path) -> Dict:
    """Train, extract and evaluate one row for one seed; returns its status record."""
    row_dir = out / "runs" / table / row_slug(row["name"]) / f"seed{seed}"
    row_dir.mkdir(parents=True, exist_ok=True)
    status_path = row_dir / "status.json"
    if status_path.is_file():
        status = json.loads(status_path.read_text())
        if status.get("state") == "finished":
            return status
    log = row_dir / "log.txt"
    extra = ["--machine.seed", str(seed)]
    if iterations is not None:
        extra += ["--max-num-iterations", str(iterations), "--optimizers.fields.scheduler.max-steps", str(iterations),
                  "--steps-per-save", str(iterations)]
    train = _casa("train", "--method", row["method"], "--recipe", recipe, "--data", str(data), "--output-dir",
                  str(row_dir), "--experiment-name", "run", "--timestamp", "run", "--", *row["argv"], *extra)
    config = row_dir / "run" / row["method"] / "run" / "config.yml"
    mesh = row_dir / "mesh.ply"
    metrics = row_dir / "metrics.json"
    extract = _casa("extract-mesh", "--load-config", str(config), "--resolution", str(resolution), "--output", str(mesh))
    evaluate = _casa("eval", "--mesh", str(mesh), "--gt", str(data / "gt_mesh.ply"), "--data", str(data),
                     "--protocol", "scannet", "--cull", "frustum-depth", "--regions", str(thresholds),
                     "--output", str(metrics))
    status = {"table": table, "row": row["name"], "seed": seed, "commands": [shlex.join(c) for c in (train, extract,
                                                                                                     evaluate)]}
    start = time.time()
    for stage, cmd in (("train", train), ("extract-mesh", extract), ("eval", evaluate)):
        code = _run(cmd, log)
        if code != 0:
            status.update(state="failed", failed_stage=stage, returncode=code, log=str(log))
            status_path.write_text(json.dumps(status, indent=2))
            return status
    result = json.loads(metrics.read_text())
    status.update(state="finished", seconds=round(time.time() - start, 1), metrics=result["metrics"],
                  regions={k: v.get("fscore") for k, v in result.get("regions", {}).items()})
    status_path.write_text(json.dumps(status, indent=2))
    return status


def _mean_spread(values: Sequence[float]) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "n/a"
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{statistics.mean(values):.3f} ± {statistics.stdev(values):.3f}"


def machine_line() -> str:
    cpu = platform.processor() or "cpu"
    try:
        cpu = next(l.split(":", 1)[1].strip() for l in Path("/proc/cpuinfo").read_text().splitlines()
                   if l.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{cpu}, {os.cpu_count()} cores, {platform.platform()}"


def write_table(table: Dict, statuses: Dict[str, List[Dict]], out: Path, header: str) -> Path:
    """``OUT/<table>.md`` and ``.csv``: mean (± std over seeds) of the paper's columns and regional F-scores."""
    columns = table["columns"]
    md = [f"# {table['caption']}", "", header, "",
          "| Row | " + " | ".join(METRIC_LABELS[c] for c in columns) + " | F planar | F transitional | F high-freq | seeds |",
          "|---" * (len(columns) + 5) + "|"]
    rows_csv = []
    for row in table["rows"]:
        runs = statuses[row["name"]]
        done = [r for r in runs if r.get("state") == "finished"]
        failed = [r for r in runs if r.get("state") != "finished"]
        cells = [_mean_spread([r["metrics"][c] for r in done]) for c in columns]
        regions = [_mean_spread([r["regions"].get(k) for r in done]) for k in REGIONS]
        seeds = f"{len(done)}/{len(runs)}" + (" (FAILED: " + ", ".join(
            f"seed {r['seed']} at {r.get('failed_stage')}" for r in failed) + ")" if failed else "")
        md.append(f"| {row['name']} | " + " | ".join(cells + regions) + f" | {seeds} |")
        for r in runs:
            rec = {"table": table["table"], "row": row["name"], "seed": r["seed"], "state": r.get("state")}
            rec.update({c: (r.get("metrics") or {}).get(c) for c in ("acc", "comp", "prec", "recall", "fscore")})
            rec.update({f"fscore_{k}": (r.get("regions") or {}).get(k) for k in REGIONS})
            rows_csv.append(rec)
    md += ["", "Commands (one row, one seed; the others differ only in their flags and --machine.seed):", ""]
    for row in table["rows"]:
        if statuses[row["name"]]:
            md.append(f"- {row['name']}: `" + "` && `".join(statuses[row['name']][0]["commands"]) + "`")
    path = out / f"{table['table']}.md"
    path.write_text("\n".join(md) + "\n")
    with (out / f"{table['table']}.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows_csv[0]))
        writer.writeheader()
        writer.writerows(rows_csv)
    return path


def run_tables(names: Sequence[str], data: Path, out: Path, recipe: str, iterations: Optional[int],
               seeds: Sequence[int], resolution: int) -> List[Path]:
    out.mkdir(parents=True, exist_ok=True)
    log = out / "setup_log.txt"
    ensure_uncertainty(data, log)
    thresholds = out / "region_thresholds.json"
    if not thresholds.is_file():
        if _run(_casa("regions", "fit", "--gt", str(data / "gt_mesh.ply"), "--output", str(thresholds)), log) != 0:
            raise RuntimeError(f"casa regions fit failed; see {log}")
    header = (f"Data `{data}`, recipe `{recipe}`, " + (f"{iterations} iterations" if iterations else "recipe iterations")
              + f", seeds {list(seeds)}, mesh {resolution}^3, ScanNet protocol (5 cm, 2 cm down-sampling), "
              f"frustum-depth culling; machine: {machine_line()}.")
    written = []
    for name in names:
        table = load_table(name)
        statuses = {}
        for row in table["rows"]:
            statuses[row["name"]] = []
            for seed in seeds:
                print(f"casa ablate: {name} / {row['name']} / seed {seed} ...", flush=True)
                status = run_row(name, row, seed, data, out, recipe, iterations, resolution, thresholds)
                print(f"casa ablate: {name} / {row['name']} / seed {seed}: {status['state']}"
                      + (f" F={status['metrics']['fscore']:.3f}" if status["state"] == "finished" else
                         f" at {status.get('failed_stage')} (log: {status.get('log')})"), flush=True)
                statuses[row["name"]].append(status)
        written.append(write_table(table, statuses, out, header))
    return written
