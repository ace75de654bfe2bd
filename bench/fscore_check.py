"""F-score on the `tiny` scene after a short `cpu`-recipe training: a git revision against the working tree.

    .venv/bin/python bench/fscore_check.py --baseline-rev REV [--steps 300] [--seeds 0,1,2] [--data DIR]

For each seed, REV (checked out into a temporary `git worktree`, removed afterwards) and the
working tree each train casa-monosdf with the `cpu` recipe for ``--steps`` steps (the cosine
schedule shortened to the same length) in their own process, one after the other, then mesh
the field (64^3, GT frame) and score it against the scene's GT mesh: F-score at 5 cm on 20k
surface samples each way. Prints one line per run and, per tree, the mean and standard
deviation over seeds: a change that keeps the results keeps the mean within the seeds' spread.
Without --data, the `tiny` synthetic scene (seed 0) is generated.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


def _module(*names):
    """The first importable of ``names`` (the layout of the imported tree's revision)."""
    import importlib

    for name in names:
        try:
            return importlib.import_module(name)
        except ImportError:
            continue
    raise ImportError(f"none of {names}")


def run_one(data: Path, steps: int, seed: int) -> dict:
    import numpy as np
    import trimesh

    import casa_plugin
    from casa_plugin.core.metrics import precision_recall_fscore, sample_surface
    from casa_plugin.ns.run_reader import LoadedRun
    from casa_plugin.ns.harness import Harness

    stages = _module("casa_plugin.experiments.stages", "casa_plugin.cli.train")
    extraction = _module("casa_plugin.ns.extraction", "casa_plugin.cli.extract_mesh")
    out = Path(tempfile.mkdtemp())
    argv = stages.trainer_argv("casa-monosdf", "cpu", data, out, "fscore", "run",
                               ["--max-num-iterations", str(steps), "--steps-per-save", str(steps),
                                "--optimizers.fields.scheduler.max-steps", str(steps),
                                "--steps-per-eval-image", "100000", "--steps-per-eval-batch", "100000"])
    config = stages.build_config("casa-monosdf", argv)
    harness = Harness(config, seed=seed)
    losses = [harness.step(step).loss for step in range(steps)]
    run = LoadedRun(config=config, pipeline=harness.pipeline, step=steps - 1, checkpoint=out, max_num_iterations=steps)
    mesh = extraction.extract_run_mesh(run, resolution=64, verbose=False)
    gt = trimesh.load(data / "gt_mesh.ply", process=False)
    pred = sample_surface(np.asarray(mesh.vertices), np.asarray(mesh.faces), 20000, seed=0)
    gt_pts = sample_surface(np.asarray(gt.vertices), np.asarray(gt.faces), 20000, seed=1)
    scores = precision_recall_fscore(pred, gt_pts, threshold=0.05)
    shutil.rmtree(out, ignore_errors=True)
    return {"package": str(Path(casa_plugin.__file__).resolve().parent), "seed": seed,
            "final_loss": float(np.mean(losses[-20:])), **{k: float(v) for k, v in scores.items()}}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--baseline-rev", required=False)
    parser.add_argument("--data", type=Path)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--_one", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args._one is not None:
        print("RESULT " + json.dumps(run_one(args.data, args.steps, args._one)), flush=True)
        return 0
    if not args.baseline_rev:
        parser.error("--baseline-rev is required")
    repo = Path(__file__).resolve().parents[1]
    data = args.data
    if data is None:
        from casa_plugin.synth import generate_dataset

        data = Path(tempfile.mkdtemp()) / "tiny"
        generate_dataset(data, preset="tiny", seed=0, verbose=False)
    tmp = Path(tempfile.mkdtemp(prefix="casa-baseline-"))
    tree = tmp / "tree"
    subprocess.run(["git", "worktree", "add", "--detach", str(tree), args.baseline_rev], cwd=repo, check=True,
                   capture_output=True)
    scores = {"baseline": [], "current": []}
    try:
        for seed in [int(s) for s in args.seeds.split(",")]:
            for key, root in (("baseline", tree), ("current", repo)):
                env = dict(os.environ, PYTHONPATH=str(root))
                proc = subprocess.run([sys.executable, __file__, "--_one", str(seed), "--data", str(data),
                                       "--steps", str(args.steps)], cwd=root, env=env, capture_output=True, text=True)
                lines = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")]
                if proc.returncode != 0 or not lines:
                    print(f"{key} seed {seed}: FAILED\n{proc.stderr[-3000:]}")
                    return 1
                res = json.loads(lines[-1][len("RESULT "):])
                if Path(res["package"]) != (root / "casa_plugin").resolve():
                    raise RuntimeError(f"{key} imported casa_plugin from {res['package']}")
                scores[key].append(res["fscore"])
                print(f"{key:8s} seed {seed}: F {res['fscore']:.4f}  precision {res['prec']:.4f}  "
                      f"recall {res['recall']:.4f}  loss(last 20) {res['final_loss']:.4f}", flush=True)
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=repo, capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)
    for key, values in scores.items():
        spread = statistics.stdev(values) if len(values) > 1 else float("nan")
        print(f"{key:8s} F mean {statistics.mean(values):.4f}  std {spread:.4f}  ({len(values)} seeds)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
