"""``casa demo`` (= ``make demo``): the whole method on an embedded synthetic scene, on CPU.

1. ``casa synth --preset room`` at a CPU-sized resolution (ground truth included);
2. ``casa precompute --kappa synthetic``: SAUA's U_sem / U_photo caches (the run page shows them);
3. ``casa train --recipe cpu`` of ``casa-sdf`` with the flags of one row of the components table
   (``--row``, default :data:`DEMO_ROW`, the configuration our study supports; docs/results);
4. ``casa extract-mesh`` in the metric GT frame;
5. ``casa eval`` (ScanNet protocol, frustum-depth culling, region-aware and thin-part scores, error
   maps);
6. a report: ``report.md`` / ``report.json`` set the result beside :data:`REFERENCE_ROW` (MonoSDF as its
   users run it) of docs/results at the same scene and budget, and ``report.html`` (``casa report run``)
   is the page to look at.
Everything lands in one folder (``--output``, default ``demo_output``).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path
from typing import Dict, List, Optional, Tuple

from casa_plugin.run_folder import CONFIG_FILE, MESH_FILE, METRICS_FILE

#: the components-table row the demo trains (its flags live in configs/ablation/components.toml): CALADT on
#: MonoSDF's uniform prior weights, the configuration the study recommends where MonoSDF's mesh is already complete
#: (docs/results/README.md). The demo trains it with xi on the lattice and nerfstudio's default training seed, where
#: the row pins per-sample xi and seed 0
DEMO_ROW = "+CALADT (uniform priors)"
#: the row the demo's result is set beside: MonoSDF as its users run it (docs/results/demo_reference.json)
REFERENCE_ROW = "MonoSDF (uniform)"
#: the ablation tables pin the paper's per-sample xi; the demo evaluates it on the lattice (exact at its corners,
#: amortised; the training default), the cheaper of the two (their costs: docs/performance.md)
DEMO_XI_POINTS = "lattice"


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("demo", help="synthetic room -> SAUA caches -> train casa-sdf (cpu recipe) -> mesh -> report",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--output", type=Path, default=Path("demo_output"), help="folder for everything (default: %(default)s)")
    p.add_argument("--preset", default="room", choices=["room", "tiny"], help="synthetic scene (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="scene seed (default: %(default)s)")
    p.add_argument("--max-num-iterations", type=int, default=None, help="override the recipe's iteration count")
    p.add_argument("--resolution", type=int, default=256, help="marching-cubes grid (default: %(default)s)")
    p.add_argument("--fresh", action="store_true", help="retrain even if a finished run exists in --output")
    p.add_argument("--row", default=DEMO_ROW, help="components-table row to train (default: %(default)s); "
                                                   "`casa ablate --list --table components` lists them")
    p.set_defaults(func=run)


def _reference(preset: str, seed: int, iterations: int) -> Optional[Tuple[Path, Dict]]:
    """docs/results' casa eval result of :data:`REFERENCE_ROW` for this scene and budget (a source checkout), or
    None."""
    from casa_plugin.experiments.recipes import recipes_dir

    path = recipes_dir().parent / "docs" / "results" / "demo_reference.json"
    if not path.is_file():
        return None
    ref = json.loads(path.read_text())
    if (ref.get("preset"), ref.get("seed"), ref.get("iterations")) != (preset, seed, iterations):
        return None
    return path, ref


def _stage(text: str) -> None:
    print(f"\n=== casa demo: {text} ===", flush=True)


def _timed(timings: Dict[str, float], key: str, start: float) -> None:
    timings[key] = round(time.time() - start, 1)


def run(args) -> int:
    out = args.output
    timings: Dict[str, float] = {}
    row = _demo_row(args.row)
    data = out / f"data-{args.preset}-seed{args.seed}"
    config, extra = _config(row, data, out, args.max_num_iterations)  # its settings checked before anything is written
    out.mkdir(parents=True, exist_ok=True)
    _synthesise(data, args.preset, args.seed, timings)
    _precompute(data, timings)
    loaded = _train(config, row, data, args.fresh, timings)
    mesh_path = _mesh(loaded, out, args.resolution, timings)
    evaluation = _evaluate(mesh_path, data, out, f"{row['method']}: {args.row} (cpu recipe)", timings)
    reference = _reference(args.preset, args.seed, loaded.max_num_iterations)
    run_dir = config.get_base_dir()
    _write_reports(out, data, row, extra, run_dir, loaded, mesh_path, evaluation, reference, args.resolution, timings)
    _run_page(run_dir, out, data, mesh_path, reference)
    print(f"casa demo: all outputs in {out.resolve()} (report.html, report.md, report.json, mesh.ply, runs/)")
    return 0


def _demo_row(name: str) -> Dict:
    from casa_plugin.cli import CasaError
    from casa_plugin.experiments.ablation_tables import load_table

    rows = {r["name"]: r for r in load_table("components")["rows"]}
    if name not in rows or rows[name].get("xi_constant_from"):
        raise CasaError(f"--row {name!r}: choose a components row that stands alone: "
                        + ", ".join(repr(n) for n, r in rows.items() if not r.get("xi_constant_from")))
    return rows[name]


def _synthesise(data: Path, preset: str, seed: int, timings: Dict[str, float]) -> None:
    from casa_plugin.synth import generate_dataset

    t0 = time.time()
    if (data / "meta_data.json").is_file():
        _stage(f"1/6 synthetic scene: reusing {data}")
    else:
        _stage(f"1/6 synthesising '{preset}' (seed {seed}) -> {data}")
        generate_dataset(data, preset=preset, seed=seed)
    _timed(timings, "synth_s", t0)


def _precompute(data: Path, timings: Dict[str, float]) -> None:
    from casa_plugin.cli import CasaError
    from casa_plugin.cli import main as casa_main
    from casa_plugin.saua.cache import MANIFEST_NAME, default_cache_dir

    if (default_cache_dir(data) / MANIFEST_NAME).is_file():
        _stage("2/6 SAUA caches: reusing them")
        return
    _stage("2/6 SAUA caches (casa precompute --kappa synthetic)")
    t0 = time.time()
    if casa_main(["precompute", "--data", str(data), "--kappa", "synthetic"]) != 0:
        raise CasaError("casa precompute failed")
    _timed(timings, "precompute_s", t0)


def _config(row: Dict, data: Path, out: Path, iterations: Optional[int]):
    """The row's trainer config (cpu recipe); CALADT's per-sample xi evaluated on the lattice
    (:data:`DEMO_XI_POINTS`), read from the config itself."""
    from casa_plugin.experiments.recipes import flags_to_argv
    from casa_plugin.experiments.stages import budget_flags, build_config, trainer_argv

    def build(flags: Dict) -> Tuple[object, List[str]]:
        extra = flags_to_argv(flags) + ([] if iterations is None else budget_flags(iterations))
        argv = trainer_argv(row["method"], "cpu", data, out / "runs", "demo", "run", extra)
        return build_config(row["method"], argv), extra

    from casa_plugin.cli import CasaError
    from casa_plugin.ns.settings import SettingsError

    try:
        config, extra = build(row["flags"])
    except SettingsError as err:  # a setting out of its range: refused before anything is written
        raise CasaError(str(err)) from None
    caladt = getattr(config.pipeline.model, "caladt", None)
    if (caladt is not None and caladt.lambda_h != 0.0 and caladt.signal == "curvature"
            and caladt.xi_points != DEMO_XI_POINTS):
        config, extra = build({**row["flags"], "pipeline.model.caladt.xi-points": DEMO_XI_POINTS})
    return config, extra


def _train(config, row: Dict, data: Path, fresh: bool, timings: Dict[str, float]):
    from casa_plugin.cli import CasaError
    from casa_plugin.experiments.config_diff import write_command_file
    from casa_plugin.experiments.stages import train
    from casa_plugin.ns.run_reader import load_run
    from casa_plugin.ns.method_configs import method_trainer_config

    _stage(f"3/6 training {row['method']} ({row['name']}) with the cpu recipe")
    config_path = config.get_base_dir() / CONFIG_FILE
    t0 = time.time()
    finished = False
    if config_path.is_file() and not fresh:
        try:
            finished = load_run(config_path, device="cpu").finished
        except Exception:  # noqa: BLE001 - an unusable previous run is simply retrained
            finished = False
    # the run's reproducing command (every option that differs from the defaults), as casa train writes it
    if finished:
        write_command_file(config, method_trainer_config(row["method"]), row["method"], data)
        print(f"reusing the finished run at {config_path} (pass --fresh to retrain)")
    else:
        from casa_plugin.experiments.stages import RunFolderTaken, own_run_folder

        try:
            with own_run_folder(config.get_base_dir(), overwrite=True, owner="casa demo"):  # the demo's own folder
                write_command_file(config, method_trainer_config(row["method"]), row["method"], data)
                train(config)
        except RunFolderTaken as err:
            raise CasaError(str(err)) from None
    _timed(timings, "train_s", t0)
    loaded = load_run(config_path, device="cpu")
    if not loaded.finished:
        raise CasaError(f"the run at {config_path} stopped at step {loaded.step} of {loaded.max_num_iterations}; "
                        "rerun `casa demo --fresh`")
    return loaded


def _mesh(loaded, out: Path, resolution: int, timings: Dict[str, float]) -> Path:
    from casa_plugin.cli import CasaError
    from casa_plugin.ns.extraction import extract_run_mesh

    _stage(f"4/6 extracting the mesh at {resolution}^3 (metric GT frame)")
    t0 = time.time()
    mesh = extract_run_mesh(loaded, resolution)
    if len(mesh.faces) == 0:
        raise CasaError("the extracted mesh is empty: training failed to form a surface")
    mesh_path = out / MESH_FILE
    mesh.export(mesh_path)
    _timed(timings, "mesh_s", t0)
    return mesh_path


def _evaluate(mesh_path: Path, data: Path, out: Path, name: str, timings: Dict[str, float]) -> Dict:
    from casa_plugin.cli import CasaError
    from casa_plugin.cli import main as casa_main
    from casa_plugin.evaluation.run import EvaluationError, EvaluationOptions, run_evaluation
    from casa_plugin.synth.writer import GT_PARTS_FILE

    _stage("5/6 evaluating against the ground-truth mesh (casa eval, ScanNet protocol)")
    t0 = time.time()
    thresholds = out / "region_thresholds.json"
    if casa_main(["regions", "fit", "--gt", str(data / "gt_mesh.ply"), "--output", str(thresholds)]) != 0:
        raise CasaError("casa regions fit failed")
    parts = data / GT_PARTS_FILE
    try:
        evaluation = run_evaluation(EvaluationOptions(
            mesh=mesh_path, gt=data / "gt_mesh.ply", data=data, protocol="scannet", cull="frustum-depth",
            regions=thresholds, error_map=out / "error_map", name=name,
            parts=parts if parts.is_file() else None, output=out / METRICS_FILE))
    except EvaluationError as err:
        raise CasaError(f"evaluation failed: {err}") from None
    _timed(timings, "eval_s", t0)
    return evaluation


PROTOCOL = "casa eval --protocol scannet --cull frustum-depth (mesh vertices, 2 cm down-sampling, 5 cm)"


def _table_line(name: str, evaluation: Dict) -> str:
    m, regions, parts = evaluation["metrics"], evaluation.get("regions") or {}, evaluation.get("parts") or {}
    hf = (regions.get("high_frequency") or {}).get("fscore")
    thin = (parts.get("thin") or {}).get("recall")
    return (f"| {name} | {m['acc']:.4f} | {m['comp']:.4f} | {m['prec']:.3f} | {m['recall']:.3f} | "
            f"{m['fscore']:.3f} | {'n/a' if hf is None else f'{hf:.3f}'} | "
            f"{'n/a' if thin is None else f'{thin:.3f}'} |\n")


def _write_reports(out: Path, data: Path, row: Dict, extra: List[str], run_dir: Path, loaded, mesh_path: Path,
                   evaluation: Dict, reference: Optional[Tuple[Path, Dict]], resolution: int, timings: Dict[str, float]) -> None:
    _stage("6/6 the report (report.md, report.json, report.html)")
    regions = evaluation.get("regions") or {}
    report = {
        "scene": str(data), "row": row["name"], "method": row["method"], "flags": extra,
        "config": str(run_dir / CONFIG_FILE), "mesh": str(mesh_path), "frame": "metric GT frame", "step": loaded.step,
        "metrics_5cm": evaluation["metrics"], "regions": regions, "parts": evaluation.get("parts") or {},
        "reference": None if reference is None else {"row": REFERENCE_ROW, "metrics_5cm": reference[1]["metrics"],
                                                     "regions": reference[1].get("regions") or {},
                                                     "parts": reference[1].get("parts") or {}},
        "protocol": PROTOCOL, "timings": timings,
        "machine": {"platform": platform.platform(), "processor": platform.processor()},
    }
    (out / "report.json").write_text(json.dumps(report, indent=2))
    table = ("| | Acc (m) | Comp (m) | Prec | Recall | F-score | F high-freq | thin recall |\n"
             "|---|---|---|---|---|---|---|---|\n" + _table_line(f"this run: {row['name']}", evaluation))
    if reference is not None:
        table += _table_line(f"{REFERENCE_ROW} (docs/results, same scene and budget)", reference[1])
    region_lines = "".join(
        f"- {name}: F-score {r['fscore']:.3f} ({100 * r['area_fraction']:.0f}% of the GT area)\n"
        for name, r in regions.items() if r.get("fscore") is not None)
    (out / "report.md").write_text(
        f"# casa demo\n\nScene `{data.name}`, {row['method']} = **{row['name']}** (`{' '.join(extra)}`), cpu recipe, "
        f"step {loaded.step}; mesh `{mesh_path.name}` (metric GT frame, {resolution}^3).\n\n{table}\n"
        f"Regions (GT curvature partition):\n{region_lines}\n{PROTOCOL}. Error maps: `error_map/error_map.png`; "
        "the page to look at: `report.html`.\n\n"
        + ("" if reference else f"No {REFERENCE_ROW} reference for this scene and budget in docs/results.\n\n")
        + f"Timings (s): {timings}\n")
    print(table)
    print(region_lines)


def _run_page(run_dir: Path, out: Path, data: Path, mesh_path: Path, reference: Optional[Tuple[Path, Dict]]) -> None:
    from casa_plugin.experiments.run_page import write_run_page

    page = write_run_page(run_dir, out / "report.html", data=data, mesh=mesh_path, metrics=out / METRICS_FILE,
                          reference=None if reference is None else (REFERENCE_ROW, reference[0]))
    print(f"casa demo: the run's page {page} ({page.stat().st_size / 1e6:.1f} MB; open it in a browser)")
