"""``casa demo`` (= ``make demo``): the whole pipeline on an embedded synthetic scene, on CPU.

1. ``casa synth --preset room`` at a CPU-sized resolution (ground truth included);
2. ``casa train --recipe cpu`` of ``casa-monosdf`` (about 10-15 minutes on 2 cores);
3. ``casa extract-mesh`` in the metric GT frame;
4. ``casa eval`` (ScanNet protocol, frustum-depth culling, region-aware F-scores, error maps) and a
   report (``report.md`` / ``report.json``): Acc, Comp, Prec, Recall, F-score at 5 cm, timings.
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
    from casa_plugin.cli import CasaError
    from casa_plugin.cli.extract_mesh import extract_run_mesh
    from casa_plugin.cli.train import build_config, trainer_argv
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

    _stage("4/4 evaluating against the ground-truth mesh (casa eval, ScanNet protocol)")
    from casa_plugin.cli import main as casa_main

    if len(mesh.faces) == 0:
        raise CasaError("the extracted mesh is empty: training failed to form a surface")
    t0 = time.time()
    thresholds = out / "region_thresholds.json"
    if casa_main(["regions", "fit", "--gt", str(data / "gt_mesh.ply"), "--output", str(thresholds)]) != 0:
        raise CasaError("casa regions fit failed")
    metrics_path = out / "metrics.json"
    if casa_main(["eval", "--mesh", str(mesh_path), "--gt", str(data / "gt_mesh.ply"), "--data", str(data),
                  "--protocol", "scannet", "--cull", "frustum-depth", "--regions", str(thresholds),
                  "--error-map", str(out / "error_map"), "--name", "casa-monosdf (cpu recipe)",
                  "--output", str(metrics_path)]) != 0:
        raise CasaError("casa eval failed")
    timings["eval_s"] = round(time.time() - t0, 1)
    evaluation = json.loads(metrics_path.read_text())
    m = evaluation["metrics"]
    regions = evaluation.get("regions", {})
    report = {
        "scene": str(data), "config": str(config_path), "mesh": str(mesh_path), "frame": "metric GT frame",
        "step": loaded.step, "metrics_5cm": m, "regions": regions,
        "protocol": "casa eval --protocol scannet --cull frustum-depth (mesh vertices, 2 cm down-sampling, 5 cm)",
        "timings": timings, "machine": {"platform": platform.platform(), "processor": platform.processor()},
    }
    (out / "report.json").write_text(json.dumps(report, indent=2))
    table = ("| Acc (m) | Comp (m) | Prec | Recall | F-score |\n|---|---|---|---|---|\n"
             f"| {m['acc']:.4f} | {m['comp']:.4f} | {m['prec']:.3f} | {m['recall']:.3f} | {m['fscore']:.3f} |\n")
    region_lines = "".join(
        f"- {name}: F-score {r['fscore']:.3f} ({100 * r['area_fraction']:.0f}% of the GT area)\n"
        for name, r in regions.items() if r.get("fscore") is not None)
    (out / "report.md").write_text(
        f"# casa demo\n\nScene `{data.name}`, casa-monosdf, cpu recipe, step {loaded.step}; mesh `{mesh_path.name}` "
        f"(metric GT frame, {args.resolution}^3).\n\n{table}\nRegions (GT curvature partition):\n{region_lines}\n"
        f"{report['protocol']}. Error maps in `error_map/`.\n\nTimings (s): {timings}\n")
    print(table)
    print(region_lines)
    print(f"casa demo: all outputs in {out.resolve()} (report.md, report.json, mesh.ply, runs/)")
    return 0
