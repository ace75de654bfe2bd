"""What ``casa ablate`` writes: ``OUT/<table>.md`` / ``.csv`` (mean and spread over seeds of the paper's
columns, regional and thin-part scores, prior mass, the commands, the machine) and ``OUT/<table>_curve.csv``
/ ``.png`` (F-score, high-frequency F and thin-part recall against iterations)."""

from __future__ import annotations

import csv
import json
import os
import platform
import statistics
from pathlib import Path
from typing import Dict, List, Optional, Sequence

from casa_plugin.experiments import provenance as P
from casa_plugin.experiments.ablation_tables import METRIC_LABELS, row_slug
from casa_plugin.run_folder import STATUS_FILE

REGIONS = ("planar", "transitional", "high_frequency")
#: a row's outcomes that are results (a rerun with the same flags keeps them): a mesh evaluated, or a
#: field with no surface at all (its zero level set never crosses the scene box)
RESULT_STATES = ("finished", "no-surface")
#: the columns of OUT/<table>.csv, one line per row and seed
CSV_FIELDS = ["table", "row", "seed", "state", "acc", "comp", "prec", "recall", "fscore",
              *[f"fscore_{k}" for k in REGIONS], "thin_recall", "thin_precision", "prior_mass", "prior_mass_relative",
              "lambda_base", "xi_mean", "seconds_per_step", "commit", "dirty", "cpu", "threads"]


def _mean_spread(values: Sequence[Optional[float]], digits: int = 3) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "n/a"
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{statistics.mean(values):.{digits}f} ± {statistics.stdev(values):.{digits}f}"


def machine_line() -> str:
    """CPU model and core count, torch version (no host names, paths or kernel strings)."""
    cpu = platform.processor() or "cpu"
    try:
        cpu = next(l.split(":", 1)[1].strip() for l in Path("/proc/cpuinfo").read_text().splitlines()
                   if l.startswith("model name"))
    except (OSError, StopIteration):
        pass
    try:
        from importlib.metadata import version

        torch_version = version("torch")
    except Exception:  # noqa: BLE001 - informational only
        torch_version = "?"
    return f"{cpu}, {os.cpu_count()} cores, torch {torch_version}"


def _mass(run: Dict, key: str) -> Optional[float]:
    return (run.get("prior_mass") or {}).get(key)


def _thin(run: Dict, key: str) -> Optional[float]:
    return ((run.get("parts") or {}).get("thin") or {}).get(key)


#: the scores of a casa eval json or a row's status.json that the tables and the run page compute with
SCORE_KEYS = (("metrics", ("acc", "comp", "prec", "recall", "fscore")), ("regions", REGIONS),
              ("parts.thin", ("recall", "prec")), ("prior_mass", ("prior_mass", "relative_to_baseline", "lambda_base")),
              ("caladt_xi", ("xi_mean",)), ("", ("seconds_per_step",)))


def not_a_number(record: Dict, path: Path) -> Optional[str]:
    """One line naming ``path`` and the first score of ``record`` (:data:`SCORE_KEYS`, casa eval's
    ``regions.NAME.fscore`` and each ``curve`` point's numbers included) that is neither a number nor empty
    (null), e.g. ``"fscore": "0.9"``; None when every score is a number."""
    def problem(key: str, value) -> Optional[str]:
        if value is None or (isinstance(value, (int, float)) and not isinstance(value, bool)):
            return None
        return (f"{path}: '{key}' is {json.dumps(value)[:60]} ({type(value).__name__}), not a number: the file was "
                "edited or written by another tool; write the value as a plain number (no quotes) or null, or make "
                "the file again (casa eval writes metrics.json, casa ablate a row's status.json)")

    if not isinstance(record, dict):
        return f"{path}: holds {type(record).__name__}, not a JSON object of scores: make the file again with casa eval"
    for group, keys in SCORE_KEYS:
        values = record
        for part in filter(None, group.split(".")):
            values = values.get(part) if isinstance(values, dict) else None
        if values is None:
            continue
        if not isinstance(values, dict):
            return problem(group, values) if not isinstance(values, (int, float)) else None
        for key in keys:
            value = values.get(key)
            if group == "regions" and isinstance(value, dict):  # casa eval: {name: {fscore, recall, ...}}
                key, value = f"{key}.fscore", value.get("fscore")
            found = problem(f"{group}.{key}" if group else key, value)
            if found:
                return found
    for n, point in enumerate(record.get("curve") or []):
        for key, value in (point.items() if isinstance(point, dict) else ()):
            found = problem(f"curve[{n}].{key}", value)
            if found:
                return found
    return None


def write_table(table: Dict, statuses: Dict[str, List[Dict]], out: Path, header: str) -> Path:
    """``OUT/<table>.md`` and ``.csv``: mean (± std over seeds) of the paper's columns, regional and thin-part
    scores, and each row's prior mass M (absolute and relative to the static-threshold baseline) and lambda_base."""
    columns = table["columns"]
    for row in table["rows"]:  # a score that is not a number (a hand-edited file) is one line, not a traceback
        for r in statuses.get(row["name"], []):
            found = not_a_number(r, out / "runs" / table["table"] / row_slug(row["name"]) / f"seed{r.get('seed')}"
                                 / STATUS_FILE)
            if found:
                raise RuntimeError(found)
    extra_columns = ["F planar", "F transitional", "F high-freq", "thin recall", "thin prec", "M", "M / M_base",
                     "λ_base", "s/step", "paper F", "seeds", "commit", "machine"]
    md = [f"# {table['caption']}", "", header, "",
          "| Row | " + " | ".join([METRIC_LABELS[c] for c in columns] + extra_columns) + " |",
          "|---" * (len(columns) + len(extra_columns) + 1) + "|"]
    rows_csv, parts_csv = [], []
    # what the GT has (a region, part labels) shows in the evaluated runs; a run without a surface scores 0
    # on exactly those columns and leaves the others empty
    evaluated = [r for runs in statuses.values() for r in runs if r.get("state") == "finished"]
    has_region = {k for k in REGIONS if any((r.get("regions") or {}).get(k) is not None for r in evaluated)}
    has_parts = any(_thin(r, "recall") is not None for r in evaluated)
    for row in table["rows"]:
        runs = statuses[row["name"]]
        done = [r for r in runs if r.get("state") in RESULT_STATES]  # a field with no surface scores F = 0
        failed = [r for r in runs if r.get("state") not in RESULT_STATES]
        cells = [_mean_spread([r["metrics"][c] for r in done]) for c in columns]
        cells += [_mean_spread([r["regions"].get(k) for r in done]) if k in has_region else "n/a" for k in REGIONS]
        cells += [_mean_spread([_thin(r, "recall") for r in done]) if has_parts else "n/a",
                  _mean_spread([_thin(r, "prec") for r in done])]
        cells += [_mean_spread([_mass(r, "prior_mass") for r in done], digits=4),
                  _mean_spread([_mass(r, "relative_to_baseline") for r in done]),
                  _mean_spread([_mass(r, "lambda_base") if _mass(r, "lambda_base_mode") != "unused" else None
                                for r in done], digits=4)]
        cells.append(_mean_spread([r.get("seconds_per_step") for r in done], digits=3))
        paper_f = (row.get("paper") or {}).get("fscore")
        cells.append(f"{paper_f:.3f}" if paper_f is not None else "")
        notes = [f"seed {r['seed']}: no surface, F = 0" for r in done if r["state"] == "no-surface"]
        notes += [f"seed {r['seed']}: " + (f"FAILED at {r.get('failed_stage')}" if r.get("state") == "failed"
                                           else "not finished") for r in failed]
        seeds = f"{len(done)}/{len(runs)}" + (f" ({'; '.join(notes)})" if notes else "")
        md.append(f"| {row['name']} | " + " | ".join(cells) + f" | {seeds} | {_per_seed(runs, P.commit_text)} | "
                  f"{_per_seed(runs, P.machine_text)} |")
        for r in runs:
            rec = {"table": table["table"], "row": row["name"], "seed": r["seed"], "state": r.get("state")}
            rec.update({c: (r.get("metrics") or {}).get(c) for c in ("acc", "comp", "prec", "recall", "fscore")})
            rec.update({f"fscore_{k}": (r.get("regions") or {}).get(k) if k in has_region else None
                        for k in REGIONS})
            rec.update(thin_recall=_thin(r, "recall") if has_parts else None, thin_precision=_thin(r, "prec"),
                       prior_mass=_mass(r, "prior_mass"), prior_mass_relative=_mass(r, "relative_to_baseline"),
                       lambda_base=_mass(r, "lambda_base"), xi_mean=(r.get("caladt_xi") or {}).get("xi_mean"),
                       seconds_per_step=r.get("seconds_per_step"))
            prov = r.get("provenance") or {}
            rec.update(commit=prov.get("commit"), dirty=prov.get("dirty"), cpu=prov.get("cpu"),
                       threads=prov.get("threads"))
            rows_csv.append(rec)
            for part, score in sorted(((r.get("parts") or {}).get("per_part") or {}).items()):
                parts_csv.append({"table": table["table"], "row": row["name"], "seed": r["seed"], "part": part,
                                  "recall": score.get("recall"), "num_gt_points": score.get("num_gt_points")})
    md += ["", "M = mean of w_prior over the training pixels and tau in [0, 1] (closed form from the cached maps), in "
           "per-ray-mean units (a run that sums the prior losses over R rays has R times its schedule's mass); "
           "M / M_base relative to the static-threshold Baseline on the same data; MonoSDF (uniform) has M = 1. "
           "s/step: wall time of the training over its steps (runs not resumed; trainings shared the machine, so this "
           "is not a benchmark: bench/ measures time side by side). "
           "paper F: the paper's F-score for its row (ScanNet, 240k iterations on a GPU; not comparable in value, "
           "only in order). A run whose field has no surface "
           "(its zero level set never crosses the scene box) scores F = 0 and recall 0, and enters the mean so; its "
           "accuracy, completeness and precision are undefined and left out. "
           "commit / machine: the code's commit (+dirty: tracked files differed from it) and the CPU model and "
           "thread count each seed's training ran with (status.json's provenance; 'before provenance': a run "
           "recorded before runs kept one).", "",
           "Commands (one row, one seed; the other seeds differ only in --machine.seed). Each training command "
           "lists every option that differs from the defaults of the code that ran it, so it reproduces the run "
           "whatever the recipe files say later. Those defaults are the paper's recipe (`--recipe paper` adds no "
           "flag), so a setting at the paper's value appears in no command: the paper-literal rows' cosine normal "
           "loss (0.003) and median-scaled L1 depth loss (0.005) among them:", ""]
    for row in table["rows"]:
        first = statuses[row["name"]][0] if statuses[row["name"]] else {}
        if first.get("commands"):
            commands = list(first["commands"])
            if first.get("reproduce"):
                commands[0] = first["reproduce"]
            md.append(f"- {row['name']}: `" + "` && `".join(commands) + "`")
    path = out / f"{table['table']}.md"
    path.write_text("\n".join(md) + "\n")
    with (out / f"{table['table']}.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=CSV_FIELDS)  # a table with no run yet: the header alone
        writer.writeheader()
        writer.writerows(rows_csv)
    if parts_csv:  # which thin parts came back: recall per GT primitive, row and seed
        with (out / f"{table['table']}_parts.csv").open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(parts_csv[0]))
            writer.writeheader()
            writer.writerows(parts_csv)
    return path


def _per_seed(runs: Sequence[Dict], text) -> str:
    """One cell from the runs' provenance: the value when every seed agrees, else each seed's."""
    values = [text(r.get("provenance")) for r in runs]
    if len(set(values)) <= 1:
        return values[0] if values else ""
    return "; ".join(f"seed {r.get('seed')}: {v}" for r, v in zip(runs, values))


def reference_row(table: Dict) -> str:
    """The row a table's differences (Δ) are taken to: the table's ``reference``, else its first row
    (MonoSDF (uniform) in every table)."""
    return table.get("reference") or table["rows"][0]["name"]


def provenance_warnings(table: Dict, statuses: Dict[str, List[Dict]]) -> List[str]:
    """One line for each Δ (a row's result minus the reference row's at the same seed) whose two runs came from
    different machines (CPU model, threads) or different code (commit, or a dirty tree against a clean one). A
    pair where either run has no provenance (a run before runs kept one) cannot be told and is not listed."""
    reference = reference_row(table)
    by_seed = {r.get("seed"): r for r in statuses.get(reference, []) if r.get("state") in RESULT_STATES}
    lines = []
    for row in table["rows"]:
        if row["name"] == reference:
            continue
        for run in statuses.get(row["name"], []):
            base = by_seed.get(run.get("seed"))
            if run.get("state") not in RESULT_STATES or base is None:
                continue
            mine, theirs = run.get("provenance"), base.get("provenance")
            found = P.differences(mine, theirs)
            what = []
            if "machine" in found:
                what.append(f"different machines ({P.machine_text(mine)} vs {P.machine_text(theirs)})")
            if "commit" in found:
                what.append(f"different commits ({P.commit_text(mine)} vs {P.commit_text(theirs)})")
            if what:
                lines.append(f"{table['table']}: Δ of '{row['name']}' to '{reference}' at seed {run.get('seed')} "
                             f"compares runs from {' and '.join(what)}")
    return lines


#: the curve figure's panels: (curve.csv column, axis label); a panel whose column no run has is left out
CURVE_PANELS = (("fscore", "F-score (5 cm)"), ("fscore_high_frequency", "high-frequency F"),
                ("thin_recall", "thin-part recall"))


def write_curve(table: Dict, statuses: Dict[str, List[Dict]], out: Path) -> Optional[Path]:
    """``OUT/<table>_curve.csv`` (every row, seed and evaluated step) and ``_curve.png`` (F-score, high-frequency F and
    thin-part recall against iterations, mean over seeds, one line per row); None when no run has a curve."""
    records = [{"row": row["name"], "seed": r["seed"], **point} for row in table["rows"]
               for r in statuses[row["name"]] if r.get("state") == "finished" for point in r.get("curve") or ()]
    if not records:
        return None
    path = out / f"{table['table']}_curve.csv"
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(records[0]))
        writer.writeheader()
        writer.writerows(records)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(key, label) for key, label in CURVE_PANELS if any(r.get(key) is not None for r in records)]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.0), squeeze=False)
    for ax, (key, label) in zip(axes[0], panels):
        for name in dict.fromkeys(r["row"] for r in records):
            by_step: Dict[int, List[float]] = {}
            for r in records:
                if r["row"] == name and r.get(key) is not None:
                    by_step.setdefault(r["step"] + 1, []).append(r[key])
            steps = sorted(by_step)
            if not steps:
                continue
            seeds = max(len(v) for v in by_step.values())
            ax.plot(steps, [statistics.mean(by_step[s]) for s in steps], marker="o",
                    label=f"{name} ({seeds} seed{'s' if seeds > 1 else ''})")
        ax.set_xlabel("iterations")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"{table['table']} table: against iterations (mean over seeds)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path.with_suffix(".png"), dpi=120)
    plt.close(fig)
    return path


def outcome(status: Dict) -> str:
    """One line for the console: the state and F, or where and why it failed."""
    state = status["state"]
    if state in RESULT_STATES:
        return (f"{state} F={status['metrics']['fscore']:.3f}"
                + (f" (same run as {status['same_run_as']})" if status.get("same_run_as") else "")
                + (" (resumed)" if status.get("resumed") else ""))
    return f"{state} at {status.get('failed_stage')} ({status.get('error') or 'log: ' + str(status.get('log'))})"
