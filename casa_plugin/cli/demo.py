"""``casa demo`` (= ``make demo``): the whole pipeline on an embedded synthetic scene, on CPU.

1. ``casa synth --preset room`` at a CPU-sized resolution (ground truth included);
2. ``casa train --recipe cpu`` of ``casa-monosdf`` (about 10-15 minutes on 2 cores);
3. ``casa extract-mesh`` in the metric GT frame;
4. a report (``report.md`` / ``report.json``): Acc, Comp, Prec, Recall, F-score at 5 cm on
   surface samples of the mesh and the GT, plus the training figures.
Everything lands in one folder (``--output``, default ``demo_output``).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("demo", help="synthetic room -> train casa-monosdf (cpu recipe) -> mesh -> report",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--output", type=Path, default=Path("demo_output"), help="folder for everything (default: %(default)s)")
    p.add_argument("--preset", default="room", choices=["room", "tiny"], help="synthetic scene (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="scene seed (default: %(default)s)")
    p.add_argument("--max-num-iterations", type=int, default=None, help="override the recipe's iteration count")
    p.add_argument("--resolution", type=int, default=256, help="marching-cubes grid (default: %(default)s)")
    p.add_argument("--fresh", action="store_true", help="retrain even if a finished run exists in --output")
    p.set_defaults(func=run)


def _stage(text: str) -> None:
    print(f"\n=== casa demo: {text} ===", flush=True)


def run(args) -> int:
    import numpy as np
    import trimesh

    from casa_plugin.cli import CasaError
    from casa_plugin.cli.extract_mesh import extract_run_mesh
    from casa_plugin.cli.train import build_config, trainer_argv
    from casa_plugin.core.metrics import precision_recall_fscore, sample_surface
    from casa_plugin.ns.checkpoint import load_run
    from casa_plugin.synth import generate_dataset

    out = args.output
    out.mkdir(parents=True, exist_ok=True)
    timings = {}
    data = out / f"data-{args.preset}-seed{args.seed}"
    t0 = time.time()
    if (data / "meta_data.json").is_file():
        _stage(f"1/4 synthetic scene: reusing {data}")
    else:
        _stage(f"1/4 synthesising '{args.preset}' (seed {args.seed}) -> {data}")
        generate_dataset(data, preset=args.preset, seed=args.seed)
    timings["synth_s"] = round(time.time() - t0, 1)

    _stage("2/4 training casa-monosdf with the cpu recipe")
    extra = [] if args.max_num_iterations is None else [
        "--max-num-iterations", str(args.max_num_iterations),
        "--optimizers.fields.scheduler.max-steps", str(args.max_num_iterations)]
    argv = trainer_argv("casa-monosdf", "cpu", data, out / "runs", "demo", "run", extra)
    config = build_config("casa-monosdf", argv)
    config_path = config.get_base_dir() / "config.yml"
    t0 = time.time()
    finished = False
    if config_path.is_file() and not args.fresh:
        try:
            finished = load_run(config_path, device="cpu").finished
        except Exception:  # noqa: BLE001 - an unusable previous run is simply retrained
            finished = False
    if finished:
        print(f"reusing the finished run at {config_path} (pass --fresh to retrain)")
    else:
        print(f"ns-train casa-monosdf {' '.join(argv)}", flush=True)
        from nerfstudio.scripts.train import main as ns_train_main

        ns_train_main(config)
    timings["train_s"] = round(time.time() - t0, 1)

    _stage(f"3/4 extracting the mesh at {args.resolution}^3 (metric GT frame)")
    t0 = time.time()
    loaded = load_run(config_path, device="cpu")
    if not loaded.finished:
        raise CasaError(f"the run at {config_path} stopped at step {loaded.step} of {loaded.max_num_iterations}; "
                        "rerun `casa demo --fresh`")
    mesh = extract_run_mesh(loaded, args.resolution)
    mesh_path = out / "mesh.ply"
    mesh.export(mesh_path)
    timings["mesh_s"] = round(time.time() - t0, 1)

    _stage("4/4 evaluating against the ground-truth mesh")
    gt = trimesh.load(data / "gt_mesh.ply", process=False)
    if len(mesh.faces) == 0:
        raise CasaError("the extracted mesh is empty: training failed to form a surface")
    pred_pts = sample_surface(np.asarray(mesh.vertices), np.asarray(mesh.faces), 200_000, seed=0)
    gt_pts = sample_surface(np.asarray(gt.vertices), np.asarray(gt.faces), 200_000, seed=1)
    metrics = precision_recall_fscore(pred_pts, gt_pts, threshold=0.05)
    report = {
        "scene": str(data), "config": str(config_path), "mesh": str(mesh_path), "frame": "metric GT frame",
        "step": loaded.step, "metrics_5cm": metrics,
        "protocol": "200k area-weighted surface samples per mesh (seeds 0/1), no culling; "
                    "the ScanNet/Replica protocols come with `casa eval`",
        "timings": timings, "machine": {"platform": platform.platform(), "processor": platform.processor()},
    }
    (out / "report.json").write_text(json.dumps(report, indent=2))
    m = metrics
    table = ("| Acc (m) | Comp (m) | Prec | Recall | F-score |\n|---|---|---|---|---|\n"
             f"| {m['acc']:.4f} | {m['comp']:.4f} | {m['prec']:.3f} | {m['recall']:.3f} | {m['fscore']:.3f} |\n")
    (out / "report.md").write_text(
        f"# casa demo\n\nScene `{data.name}`, casa-monosdf, cpu recipe, step {loaded.step}; mesh `{mesh_path.name}` "
        f"(metric GT frame, {args.resolution}^3).\n\n{table}\n{report['protocol']}.\n\nTimings (s): {timings}\n")
    print(table)
    print(f"casa demo: all outputs in {out.resolve()} (report.md, report.json, mesh.ply, runs/)")
    return 0
