"""CASA turned on in a trained MonoSDF run: its TensorBoard curves beside a casa-sdf run trained from scratch.

    .venv/bin/python bench/toggle_curve.py --work DIR --output docs/figures/toggle_curve.png [--steps 200]

On a ``casa synth --preset tiny`` scene (with its SAUA caches) it trains casa-monosdf for ``--steps`` steps, then
casa-sdf for ``--steps`` more from that checkpoint (``--load-dir``: CASA turned on), and casa-sdf for ``--steps``
steps from scratch, all with the ``cpu`` recipe; it reads the TensorBoard scalars each casa-sdf run logged (tau,
CALADT's gate, the mean SAUA weight) and plots them against the step CASA has been on. Writes the PNG and a JSON
beside it with the curves and every command. The curriculum of the toggled run should be the fresh run's,
shifted by the steps of the MonoSDF run.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Dict, List

SCALARS = {"tau": "Train Metrics Dict/tau", "gate": "Train Metrics Dict/caladt_gate",
           "w_prior": "Train Metrics Dict/saua_w_prior_mean"}


def _casa(*args: str) -> List[str]:
    return [sys.executable, "-m", "casa_plugin.cli", *args]


def _run(cmd: List[str], log: Path) -> None:
    with log.open("a") as handle:
        handle.write("$ " + shlex.join(["casa", *cmd[3:]]) + "\n")
        handle.flush()
        code = subprocess.run(cmd, stdout=handle, stderr=subprocess.STDOUT, cwd=log.parent).returncode
    if code != 0:
        raise SystemExit(f"toggle_curve: `{shlex.join(['casa', *cmd[3:]])}` failed ({code}); see {log}")


def read_scalars(run_dir: Path) -> Dict[str, List[List[float]]]:
    """{name: [[step, value], ...]} of :data:`SCALARS` from a run folder's TensorBoard events."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    events.Reload()
    tags = set(events.Tags()["scalars"])
    return {name: [[e.step, e.value] for e in events.Scalars(tag)] for name, tag in SCALARS.items() if tag in tags}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, required=True, help="folder for the scene and the runs")
    parser.add_argument("--output", type=Path, required=True, help="the PNG to write (a .json beside it)")
    parser.add_argument("--steps", type=int, default=200, help="steps of each run (default: %(default)s)")
    args = parser.parse_args(argv)
    work, steps = args.work.resolve(), args.steps
    work.mkdir(parents=True, exist_ok=True)
    log = work / "log.txt"
    data, out = Path("scene"), Path("runs")  # relative to --work, where the commands run
    budget = ["--max-num-iterations", str(steps), "--logging.steps-per-log", "5", "--machine.seed", "0"]
    commands = [
        _casa("synth", "--preset", "tiny", "--output", str(data), "--seed", "0", "--force"),
        _casa("precompute", "--data", str(data), "--kappa", "synthetic", "--force"),
        _casa("train", "--method", "casa-monosdf", "--recipe", "cpu", "--data", str(data), "--output-dir", str(out),
              "--timestamp", "monosdf", "--overwrite", "--", *budget),
        _casa("train", "--method", "casa-sdf", "--recipe", "cpu", "--data", str(data), "--output-dir", str(out),
              "--timestamp", "casa-on", "--overwrite", "--", *budget, "--load-dir",
              str(out / data.name / "casa-monosdf" / "monosdf" / "nerfstudio_models")),
        _casa("train", "--method", "casa-sdf", "--recipe", "cpu", "--data", str(data), "--output-dir", str(out),
              "--timestamp", "fresh", "--overwrite", "--", *budget),
    ]
    for cmd in commands:
        _run(cmd, log)
    runs = {"casa-sdf turned on at step %d of a casa-monosdf run" % steps: (
                work / out / data.name / "casa-sdf" / "casa-on", steps),
            "casa-sdf from scratch": (work / out / data.name / "casa-sdf" / "fresh", 0)}
    curves = {label: read_scalars(folder) for label, (folder, _) in runs.items()}

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(SCALARS), figsize=(4.2 * len(SCALARS), 3.2))
    for ax, name in zip(axes, SCALARS):
        for (label, (_, start)), style in zip(runs.items(), ("-", "--")):
            points = curves[label].get(name, [])
            ax.plot([s - start for s, _ in points], [v for _, v in points], style, label=label, lw=1.6)
        ax.set_xlabel("steps since CASA was turned on")
        ax.set_title({"tau": "τ (training progress)", "gate": "CALADT gate g(τ)",
                      "w_prior": "mean SAUA weight of the batch"}[name])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    args.output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.output, dpi=110)
    record = {"steps": steps, "commands": [shlex.join(["casa", *c[3:]]) for c in commands], "curves": curves,
              "starts": {label: start for label, (_, start) in runs.items()}}
    args.output.with_suffix(".json").write_text(json.dumps(record, indent=1))
    print(f"toggle_curve: wrote {args.output} and {args.output.with_suffix('.json')}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
