"""``casa report run``: one self-contained HTML page per run, for a person to read in a browser.

A run is what the project's tools leave on disk, in one of two layouts (told apart by what is there):

1. an ablation row folder of ``casa ablate`` (``OUT/runs/<table>/<row>/seed<N>/``): ``mesh.ply`` (metric
   GT frame) and its ``mesh.json``, ``metrics.json`` (``casa eval``), ``status.json`` (with the F-score
   curve of ``--curve-every``) and the nerfstudio run folder ``run/<method>/run/``;
2. a nerfstudio run folder (``config.yml``, ``nerfstudio_models/``, ``saua_mass.json``,
   ``casa_command.json``) with the mesh and the metrics named explicitly (``casa demo``'s ``mesh.ply`` and
   ``metrics.json``).

The page shows the sections of :data:`SECTIONS` in order (the maps and 3D views are of the meshes as ``casa
eval`` scored them, culled by its rule); a piece the run lacks is replaced by a one-line note. Every image is a
``data:`` PNG and plotly.js is inlined from the installed package: the page loads nothing.
"""

from __future__ import annotations

import base64
import csv
import html
import json
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from casa_plugin.run_folder import CONFIG_FILE, MESH_FILE, METRICS_FILE, MODEL_DIR, SAUA_MASS_FILE, STATUS_FILE

#: faces whose centre lies above this fraction of the GT's height are left out of the 3D view (the ceiling)
CEILING_CUT = 0.9
#: the page's sections, in order: the header (method, dataset, steps, the reproducing command), the metrics (and a
#: reference row with the differences), the prediction coloured by accuracy and the GT by completeness (stills and
#: plotly Mesh3d views), the mesh coloured by its normals, F against iterations, the SAUA maps of two views, the
#: annealing curve, and the mesh coloured by the NeuS sharpness s(x)
SECTIONS = ("header", "metrics", "error-maps", "view-3d", "mesh-views", "curve", "saua-maps", "annealing", "sharpness")
#: region F-score columns of the metrics table (casa eval's ``regions``)
REGIONS = (("planar", "F planar"), ("transitional", "F transitional"), ("high_frequency", "F high-freq."))


class RunPageError(ValueError):
    """A run folder the page cannot be made of; the message names what is missing and the command that makes it."""


@dataclass
class RunFiles:
    """Where a run's pieces are on disk (see the module docstring for the two layouts)."""

    run_dir: Path  #: the nerfstudio run folder (config.yml)
    mesh: Path
    metrics: Path
    sidecar: Dict  #: the mesh's mesh.json (casa extract-mesh: frame, step, resolution), {} when absent
    row_dir: Optional[Path] = None  #: the ablation row folder, when there is one
    status: Optional[Dict] = None  #: its status.json


def _read_json(path: Path) -> Optional[Dict]:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def find_run(run_dir: Path, mesh: Optional[Path] = None, metrics: Optional[Path] = None) -> RunFiles:
    """The run's files; refused with a :class:`RunPageError` naming what is missing and how to make it."""
    run_dir = Path(run_dir)
    row_dir, status = None, None
    if (run_dir / CONFIG_FILE).is_file():
        ns_dir = run_dir
    elif (run_dir / STATUS_FILE).is_file() or (run_dir / "run").is_dir():
        row_dir, status = run_dir, _read_json(run_dir / STATUS_FILE) or {}
        method = status.get("method")
        found = [run_dir / "run" / method / "run"] if method else sorted(run_dir.glob("run/*/run"))
        if not found or not (found[0] / CONFIG_FILE).is_file():
            raise RunPageError(f"{run_dir} holds no nerfstudio run folder run/<method>/run/config.yml: train it "
                               "with `casa ablate` (or `casa train`)")
        ns_dir = found[0]
        mesh, metrics = mesh or run_dir / MESH_FILE, metrics or run_dir / METRICS_FILE
    else:
        raise RunPageError(f"{run_dir} is neither an ablation row folder (status.json, run/<method>/run/) nor a "
                           "nerfstudio run folder (config.yml)")
    config = ns_dir / CONFIG_FILE
    if mesh is None or not Path(mesh).is_file():
        raise RunPageError(f"no mesh{f' {mesh}' if mesh else ''} for {run_dir}: make it with `casa extract-mesh "
                           f"--load-config {config} --output {mesh or 'MESH.ply'}`"
                           + ("" if mesh else " and pass --mesh MESH.ply"))
    if metrics is None or not Path(metrics).is_file():
        raise RunPageError(f"no metrics{f' {metrics}' if metrics else ''} for {run_dir}: make them with `casa eval "
                           f"--mesh {mesh} --gt DATA/gt_mesh.ply --data DATA --protocol scannet "
                           f"--output {metrics or 'METRICS.json'}`"
                           + ("" if metrics else " and pass --metrics METRICS.json"))
    sidecar = _read_json(Path(mesh).with_suffix(".json")) or {}
    if sidecar.get("frame", "gt") != "gt":
        raise RunPageError(f"{mesh} is in the {sidecar['frame']} frame; the page measures in the metric GT frame: "
                           f"extract it with `casa extract-mesh --load-config {config} --output MESH.ply` (--frame gt)")
    return RunFiles(run_dir=ns_dir, mesh=Path(mesh), metrics=Path(metrics), sidecar=sidecar, row_dir=row_dir,
                    status=status)


# ----------------------------------------------------------------------------- HTML pieces
def _e(text) -> str:
    return html.escape(str(text))


def _img(png: bytes, alt: str) -> str:
    return f'<img alt="{_e(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode("ascii")}">'


def _section(key: str, title: str, caption: str, body: str) -> str:
    return (f'<section id="{key}" data-state="shown"><h2>{_e(title)}</h2><p class="caption">{_e(caption)}</p>'
            f"{body}</section>")


def _left_out(key: str, title: str, note: str) -> str:
    return (f'<section id="{key}" data-state="left-out"><h2>{_e(title)}</h2>'
            f'<p class="note">Left out: {_e(note)}</p></section>')


# ----------------------------------------------------------------------------- metrics
def _row_values(result: Dict, mass: Optional[Dict]) -> Dict[str, Optional[float]]:
    """The table's numbers of one evaluation (a casa eval json, or an ablation status.json)."""
    values = {k: (result.get("metrics") or {}).get(k) for k in ("acc", "comp", "prec", "recall", "fscore")}
    if "regions" in result:
        for key, _ in REGIONS:  # casa eval: {name: {fscore, ...}}; status.json: {name: fscore}
            region = result["regions"].get(key)
            values[f"fscore_{key}"] = region.get("fscore") if isinstance(region, dict) else region
    if result.get("parts"):
        thin = result["parts"].get("thin") or {}
        values.update(thin_recall=thin.get("recall"), thin_prec=thin.get("prec"))
    if mass:
        values["prior_mass"] = mass.get("prior_mass")
    return values


#: the metrics tables: (heading, [(key, column label, +1 higher is better / -1 lower / 0 neither)])
METRIC_TABLES = (
    ("ScanNet protocol", [("acc", "Acc (m)", -1), ("comp", "Comp (m)", -1), ("prec", "Prec", 1),
                          ("recall", "Recall", 1), ("fscore", "F-score", 1)]),
    ("Regions, thin parts and prior mass", [(f"fscore_{k}", label, 1) for k, label in REGIONS]
     + [("thin_recall", "thin recall", 1), ("thin_prec", "thin prec", 1), ("prior_mass", "prior mass M", 0)]),
)


def metrics_table(result: Dict, mass: Optional[Dict], reference: Optional[Tuple[str, Dict, Optional[Dict]]]) -> str:
    """The metrics as two HTML tables (:data:`METRIC_TABLES`): this run, and the reference and the differences
    when given; each number cell holds its exact value in ``data-value``."""
    rows = [("run", "this run", _row_values(result, mass))]
    if reference is not None:
        rows.append(("reference", reference[0], _row_values(reference[1], reference[2])))

    def number(key: str, value: float, sign: str = "") -> str:
        return f"{value:{sign}.{4 if key in ('acc', 'comp', 'prior_mass') else 3}f}"

    tables = []
    for heading, columns in METRIC_TABLES:
        columns = [c for c in columns if any(c[0] in values for _, _, values in rows)]
        if not columns:
            continue
        body = []
        for kind, name, values in rows:
            cells = "".join(f'<td data-key="{k}" data-value="{"" if values.get(k) is None else repr(float(values[k]))}'
                            f'">{"n/a" if values.get(k) is None else number(k, values[k])}</td>' for k, _, _ in columns)
            body.append(f'<tr data-row="{kind}"><th>{_e(name)}</th>{cells}</tr>')
        if reference is not None:
            diff = []
            for key, _, better in columns:
                a, b = rows[0][2].get(key), rows[1][2].get(key)
                if a is None or b is None:
                    diff.append("<td>n/a</td>")
                    continue
                verdict = "" if better == 0 or a == b else (
                    ' class="better"' if (a - b) * better > 0 else ' class="worse"')
                diff.append(f"<td{verdict}>{number(key, a - b, '+')}</td>")
            body.append('<tr data-row="difference"><th>difference</th>' + "".join(diff) + "</tr>")
        head = "".join(f"<th>{_e(label)}</th>" for _, label, _ in columns)
        tables.append(f'<h3>{_e(heading)}</h3><div class="scroll"><table class="metrics"><thead><tr><th></th>{head}'
                      f'</tr></thead><tbody>{"".join(body)}</tbody></table></div>')
    return "".join(tables)


# ----------------------------------------------------------------------------- the run's other figures
def _curve_points(files: RunFiles) -> Optional[List[Dict]]:
    """F against iterations: status.json's ``curve``, else this row's lines of ``OUT/<table>_curve.csv``."""
    status = files.status or {}
    if status.get("curve"):
        return status["curve"]
    if files.row_dir is None or not status.get("table"):
        return None
    table_csv = files.row_dir.parents[3] / f"{status['table']}_curve.csv" if len(files.row_dir.parents) > 3 else None
    if table_csv is None or not table_csv.is_file():
        return None
    points = []
    with table_csv.open() as handle:
        for record in csv.DictReader(handle):
            if record["row"] == status.get("row") and record["seed"] == str(status.get("seed")):
                point = {k: float(v) if v else None for k, v in record.items() if k.startswith("fscore")}
                points.append(dict(point, step=int(record["step"])))
    return points or None


def _saua_sections(data: Path, config, mass: Optional[Dict]) -> List[str]:
    """The SAUA maps of two views and the annealing curve, or their notes (no cache)."""
    from casa_plugin.dataset.validate import DataFormatError
    from casa_plugin.experiments.figures import annealing_figure, png_bytes, uncertainty_figure
    from casa_plugin.saua.cache import UncertaintyCacheError, dataset_cache

    try:
        cache, rgbs = dataset_cache(data)
    except (UncertaintyCacheError, DataFormatError) as err:
        note = (f"the dataset has no usable SAUA cache ({str(err).splitlines()[0]}); make it with "
                f"`casa precompute --data {data}`")
        return [_left_out("saua-maps", "SAUA uncertainty maps", note), _left_out("annealing", "SAUA annealing", note)]
    views = sorted({0, len(rgbs) // 2})
    maps = "".join(_img(png_bytes(uncertainty_figure(cache, rgbs, k, width=12.5), dpi=110), f"SAUA maps of view {k}")
                   for k in views)
    saua = getattr(getattr(getattr(config, "pipeline", None), "model", None), "saua", None)  # casa-sdf's settings
    lambda_base = getattr(saua, "lambda_base", None)
    if not isinstance(lambda_base, (int, float)):  # "matched": the value it was set to is in saua_mass.json
        lambda_base = (mass or {}).get("lambda_base")
    fig, _ = annealing_figure(cache, lambda_base, getattr(saua, "eta", None), getattr(saua, "eps", None),
                                   getattr(saua, "sources", "both"))
    whose = "the paper's (the run has no SAUA schedule)" if saua is None else (
        "this run's" + ("" if getattr(saua, "schedule", "annealing") == "annealing"
                        else f" (its own schedule is {saua.schedule})"))
    return [
        _section("saua-maps", "SAUA uncertainty maps",
                 f"Views {' and '.join(map(str, views))} of {len(rgbs)}: RGB | U_sem (semantic, from kappa) | U_photo "
                 "(multi-view photometric) | U_total = max of both, 0 = trusted prior, 1 = untrusted "
                 "(DATA/casa_uncertainty).", maps),
        _section("annealing", "SAUA annealing curve",
                 f"The prior weight w_prior against training progress tau for the 10th and 90th percentile of U_total "
                 f"over the dataset, with {whose} lambda_base, eta, epsilon (Eq. saua).",
                 _img(png_bytes(fig, dpi=100), "annealing curve")),
    ]


def _sharpness_section(config_path: Path, resolution: int, log) -> str:
    """The mesh coloured by s(x), or its note: no readable checkpoint, or an s(x) that is one constant (no CALADT).

    ``casa_plugin.ns.sharpness_report`` computes s(x) and writes the coloured mesh (PLY, metric GT frame); it is
    drawn here with the page's renderer, flat-shaded faces like the other views."""
    import trimesh

    from casa_plugin.experiments.figures import coloured_views_figure, png_bytes
    from casa_plugin.ns.checkpoint import CheckpointError
    from casa_plugin.ns.sharpness_report import sharpness_report

    log(f"casa report run: sharpness s(x) at {resolution}^3 (loads the trained model)")
    title = "NeuS sharpness s(x)"
    with tempfile.TemporaryDirectory(prefix="casa-sharpness-") as tmp:
        try:
            summary = sharpness_report(config_path, Path(tmp) / "sharpness.png", resolution=resolution)
        except (CheckpointError, FileNotFoundError, ValueError) as err:
            return _left_out("sharpness", title, f"no sharpness figure: {str(err).splitlines()[0]}")
        mesh = trimesh.load(summary["ply"], process=False)
    if summary["s_max"] - summary["s_min"] <= 1e-4 * summary["inv_s"]:  # a one-colour figure would show nothing
        return _left_out("sharpness", title,
                         f"s(x) = inv_s = {summary['inv_s']:.2f} at every vertex (step {summary['step']}): the run has "
                         "no CALADT modulation (lambda_H = 0, or its gate is still closed), so there is nothing to "
                         "colour.")
    faces = np.asarray(mesh.faces)
    face_rgb = np.asarray(mesh.visual.vertex_colors)[:, :3][faces].mean(axis=1) / 255.0
    # the range sharpness_report maps its turbo colours over
    value_range = (summary["inv_s"], max(summary["s_max"], summary["inv_s"] * 1.0001))
    fig = coloured_views_figure(np.asarray(mesh.vertices), faces, face_rgb, "turbo", value_range,
                                "NeuS sharpness s(x) = inv_s * Psi_H")
    return _section("sharpness", title,
                    f"The mesh re-extracted at {resolution}^3 and coloured by the NeuS sharpness s(x) = inv_s * Psi_H "
                    f"(CALADT's modulation; inv_s = {summary['inv_s']:.2f} where it is off): s in "
                    f"[{summary['s_min']:.2f}, {summary['s_max']:.2f}] at step {summary['step']}.",
                    _img(png_bytes(fig, dpi=100), "the mesh coloured by the NeuS sharpness"))


def _header(files: RunFiles, config, data: Path, result: Dict) -> Tuple[str, str]:
    """The page title and the header section: method, dataset, steps, the commands that reproduce the run."""
    from casa_plugin.experiments.config_diff import COMMAND_FILE
    from casa_plugin.ns.checkpoint import checkpoint_files

    command = _read_json(files.run_dir / COMMAND_FILE) or {}
    sidecar = files.sidecar
    method = command.get("method") or getattr(config, "method_name", None) or "unknown method"
    total = command.get("max_num_iterations") or getattr(config, "max_num_iterations", None)
    checkpoints = checkpoint_files(files.run_dir / MODEL_DIR)
    step = sidecar.get("step", checkpoints[0][0] if checkpoints else None)
    steps = f"{total} iterations" if total else "unknown"
    if step is not None:
        steps += f" (mesh from the checkpoint of step {step}" + (
            f", marching cubes {sidecar['resolution']}^3)" if sidecar.get("resolution") else ")")
    status = files.status or {}
    params = result.get("parameters") or {}
    rows = [("method", method), ("dataset", str(data)), ("steps", steps),
            ("evaluation", f"{result.get('protocol', '?')} protocol, threshold "
                           f"{params.get('threshold', 0.05) * 100:g} cm, culling {params.get('cull', '?')}"),
            ("mesh", str(files.mesh)), ("run folder", str(files.run_dir))]
    if status.get("table"):
        rows.insert(1, ("ablation row", f"{status['table']} / {status.get('row')} / seed {status.get('seed')}"))
    commands = []
    if command.get("typed"):  # as the user typed it; the every-flag form below it, folded
        commands.append(("train", command["typed"]))
    elif command.get("command"):
        commands.append(("train", command["command"]))
    commands += list(zip(("mesh", "evaluate"), (status.get("commands") or [])[1:]))  # casa ablate's other stages
    body = '<table class="facts">' + "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in rows) + "</table>"
    body += "".join(f'<h3>{_e(stage)}</h3><pre class="command">{_e(text)}</pre>' for stage, text in commands[:1])
    if command.get("typed") and command.get("command"):
        body += ('<details class="every-flag"><summary>the same training with every option that differs from the '
                 "code's defaults (reproduces it whatever the recipe files say later)</summary>"
                 f'<pre class="command">{_e(command["command"])}</pre></details>')
    body += "".join(f'<h3>{_e(stage)}</h3><pre class="command">{_e(text)}</pre>' for stage, text in commands[1:])
    if not command.get("command"):
        body += f'<p class="note">Left out: no reproducing command ({COMMAND_FILE} is missing in the run folder).</p>'
    label = f"{method}: {status['row']}" if status.get("row") else (result.get("name") or method)
    title = f"{label} on {data.name}"
    return title, _section("header", "Run", "What was trained on which data, and the commands that reproduce it "
                           "(training with every non-default option, then mesh extraction and evaluation).", body)


def _data_dir(data: Optional[Path], config, result: Dict) -> Path:
    """--data, else the dataset the run's config names, else the one casa eval was given."""
    candidates = [data] if data is not None else [
        getattr(getattr(getattr(config, "pipeline", None), "datamanager", None), "data", None),
        (result.get("inputs") or {}).get("data")]
    for candidate in candidates:
        if candidate and (Path(candidate) / "gt_mesh.ply").is_file():
            return Path(candidate)
    named = ", ".join(str(c) for c in candidates if c) or "no path the run names"
    raise RunPageError(f"no dataset with gt_mesh.ply ({named}): pass --data DIR (the sdfstudio dataset of the run)")


def write_run_page(run_dir: Path, output: Path, data: Optional[Path] = None, mesh: Optional[Path] = None,
                   metrics: Optional[Path] = None, reference: Optional[Tuple[str, Path]] = None,
                   sharpness: bool = True, sharpness_resolution: int = 96, log=print) -> Path:
    """Write the run's page to ``output`` (one HTML file) and return its path.

    Args:
        run_dir: an ablation row folder or a nerfstudio run folder (module docstring).
        data: the dataset (default: the one the run's config names).
        mesh, metrics: the mesh (metric GT frame) and its ``casa eval`` json (default: the row folder's).
        reference: (name, metrics json) of a second row to compare with.
        sharpness: draw the s(x) figure (loads the trained model; ``sharpness_resolution``^3 marching cubes).
    Raises:
        RunPageError: a missing mesh, metrics or dataset (one line naming the command that makes it).
    """
    from casa_plugin.core.metrics import nearest_distances
    from casa_plugin.evaluation.meshes import MeshFileError, load_mesh
    from casa_plugin.fileio import atomic_write_bytes
    from casa_plugin.ns.checkpoint import CheckpointError
    from casa_plugin.ns.run_reader import read_config

    from casa_plugin.experiments.ablation_report import not_a_number

    files = find_run(run_dir, mesh, metrics)
    result = _read_json(files.metrics)
    if not isinstance(result, dict) or "metrics" not in result:
        raise RunPageError(f"{files.metrics} is not the output of `casa eval` (no 'metrics'): rerun casa eval")
    for record, path in ((result, files.metrics), (files.status, files.row_dir and files.row_dir / STATUS_FILE)):
        found = not_a_number(record, path) if record else None
        if found:  # e.g. "fscore": "0.9": one line naming the file and the key, not a traceback in the table
            raise RunPageError(found)
    try:
        config = read_config(files.run_dir / CONFIG_FILE)
    except CheckpointError as err:
        log(f"casa report run: warning: {err}")
        config = None
    data = _data_dir(data, config, result)
    mass = _read_json(files.run_dir / SAUA_MASS_FILE)
    ref = _reference_row(reference)
    try:
        pred_v, pred_f = load_mesh(files.mesh, "predicted")
        gt_v, gt_f = load_mesh(data / "gt_mesh.ply", "GT")
    except MeshFileError as err:
        raise RunPageError(str(err)) from None
    if len(pred_f) == 0:
        raise RunPageError(f"{files.mesh} has no faces: the page draws a mesh; extract one with `casa extract-mesh`")
    cap = float((result.get("parameters") or {}).get("threshold", 0.05))
    (pred_v, pred_f), (gt_v, gt_f), culled = _as_evaluated(result, data, (pred_v, pred_f), (gt_v, gt_f), log)
    title, header = _header(files, config, data, result)
    log(f"casa report run: {title}: distances between {len(pred_v)} predicted and {len(gt_v)} GT vertices")
    acc, comp = nearest_distances(pred_v, gt_v), nearest_distances(gt_v, pred_v)

    sections = [header, _metrics_section(result, mass, ref, cap)]
    sections += _mesh_sections(pred_v, pred_f, acc, gt_v, gt_f, comp, cap, culled)
    sections.append(_curve_section(files))
    log("casa report run: SAUA figures")
    sections += _saua_sections(data, config, mass)
    sections.append(_sharpness_section(files.run_dir / CONFIG_FILE, sharpness_resolution, log) if sharpness
                    else _left_out("sharpness", "NeuS sharpness s(x)", "skipped (--no-sharpness)."))
    page = _page(title, sections)
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(output, page.encode("utf-8"))
    return output


def _reference_row(reference: Optional[Tuple[str, Path]]) -> Optional[Tuple[str, Dict, Optional[Dict]]]:
    """(name, casa eval result, prior mass) of the row to compare with, or None."""
    if reference is None:
        return None
    from casa_plugin.experiments.ablation_report import not_a_number

    ref_result = _read_json(reference[1])
    if not isinstance(ref_result, dict) or "metrics" not in ref_result:
        raise RunPageError(f"--reference {reference[1]} is not a casa eval json or an ablation status.json")
    found = not_a_number(ref_result, reference[1])
    if found:
        raise RunPageError(f"--reference {found}")
    ref_mass = ref_result.get("prior_mass") or (_read_json(Path(reference[1]).parent / STATUS_FILE) or {}).get(
        "prior_mass")
    return reference[0], ref_result, ref_mass


def _metrics_section(result: Dict, mass: Optional[Dict], ref, cap: float) -> str:
    return _section(
        "metrics", "Metrics",
        f"casa eval's scores: Acc and Comp are mean distances in metres, the others fractions within {cap * 100:g} cm; "
        "regions are the GT's curvature partition; M is the mean prior weight over pixels and training "
        "(saua_mass.json); n/a: not measured"
        + (f"; under it {ref[0]} and the difference, this run minus it (green: better, red: worse)." if ref else "."),
        metrics_table(result, mass, ref))


def _as_evaluated(result: Dict, data: Path, pred: Tuple, gt: Tuple, log) -> Tuple[Tuple, Tuple, str]:
    """The meshes as ``casa eval`` scored them, culled by its own rule (``frustum``, ``frustum-depth``; the GT too
    where it was culled): the maps show what the scores measured, not surface no camera saw (e.g. a shell the
    field grew above the ceiling). Returns (pred, gt, a caption note); other rules leave the meshes as they are."""
    from casa_plugin.evaluation.culling import load_views
    from casa_plugin.evaluation.protocols import cull_mesh

    params = result.get("parameters") or {}
    mode = params.get("cull", "none")
    if mode not in ("frustum", "frustum-depth"):
        return pred, gt, ""
    tolerance = float((result.get("culling") or {}).get("depth_tolerance", 0.05))
    try:
        views, _ = load_views(data)
        pred = cull_mesh(*pred, views, mode, depth_tolerance=tolerance)[:2]
        if params.get("cull_gt"):
            gt = cull_mesh(*gt, views, mode, depth_tolerance=tolerance)[:2]
    except (ValueError, OSError) as err:
        log(f"casa report run: warning: the meshes are drawn unculled ({err})")
        return pred, gt, ""
    also = " and the GT" if params.get("cull_gt") else ""
    return pred, gt, f" Both as casa eval scored them: the prediction{also} culled by '{mode}' (unseen parts left out)."


def _mesh_sections(pred_v, pred_f, acc, gt_v, gt_f, comp, cap: float, culled: str = "") -> List[str]:
    """The error maps (still and 3D) and the mesh itself."""
    from casa_plugin.experiments.figures import (MAX_3D_FACES, distance_views_figure, mesh3d_div, normal_views_figure,
                                                 png_bytes)

    error_maps = "".join(
        f"<h3>{heading}</h3>" + _img(png_bytes(distance_views_figure(v, f, d, cap, label), dpi=100), heading)
        for heading, v, f, d, label in (("Prediction, by accuracy", pred_v, pred_f, acc, "accuracy: d(pred -> GT)"),
                                        ("GT, by completeness", gt_v, gt_f, comp, "completeness: d(GT -> pred)")))
    z_cut = gt_v[:, 2].min() + CEILING_CUT * np.ptp(gt_v[:, 2])
    return [_section(
        "error-maps", "Accuracy and completeness maps",
        f"The prediction coloured by accuracy (each predicted vertex's distance to the GT), then the GT coloured "
        f"by completeness (each GT vertex's distance to the prediction); blue = 0, red = {cap * 100:g} cm or more. "
        "Orthographic, back faces hidden (the room is seen from outside, through its ceiling)." + culled, error_maps),
        _section(
        "view-3d", "Interactive 3D view",
        f"The same colours in 3D (drag to turn, scroll to zoom): the prediction, then the GT; faces above "
        f"{CEILING_CUT:.0%} of the GT's height (the ceiling) are left out, meshes over {MAX_3D_FACES // 1000}k faces "
        "are simplified by vertex clustering.",
        '<h3>Prediction, by accuracy</h3>' + mesh3d_div(pred_v, pred_f, acc, cap, z_cut, "view3d-pred")
        + '<h3>GT, by completeness</h3>' + mesh3d_div(gt_v, gt_f, comp, cap, z_cut, "view3d-gt")),
        _section(
        "mesh-views", "The reconstructed mesh",
        "The predicted mesh itself, coloured by its normals (red x, green y, blue z, in the metric GT frame), "
        "orthographic.", _img(png_bytes(normal_views_figure(pred_v, pred_f), dpi=75), "the reconstructed mesh"))]


def _curve_section(files: RunFiles) -> str:
    from casa_plugin.experiments.figures import curve_figure, png_bytes

    points = _curve_points(files)
    if not points:
        return _left_out("curve", "F-score against iterations", "the run has no F-against-iterations curve (casa "
                         "ablate --curve-every N keeps and evaluates intermediate checkpoints).")
    return _section("curve", "F-score against iterations",
                    "casa eval's F-score of the checkpoints kept during training (casa ablate --curve-every).",
                    _img(png_bytes(curve_figure(points, "F-score against iterations"), dpi=100), "F curve"))


#: the page's whole style (no web fonts, no external sheet)
CSS = """
body { margin: 0; background: #eef0f3; color: #1d2430; line-height: 1.45;
       font-family: system-ui, -apple-system, "Segoe UI", Roboto, "Helvetica Neue", Arial, sans-serif; }
main { max-width: 940px; margin: 0 auto; padding: 24px 28px 40px; background: #fff; }
h1 { font-size: 1.55em; margin: 0 0 2px; }
h2 { font-size: 1.2em; margin: 30px 0 4px; padding-bottom: 3px; border-bottom: 1px solid #d8dce2; }
h3 { font-size: 1em; margin: 12px 0 4px; color: #3a4352; }
p.caption { color: #4a5563; margin: 0 0 10px; font-size: 0.92em; } p.note { background: #fff6dc; border-left: 4px solid #e0a800; padding: 6px 10px; font-size: 0.92em; }
img { display: block; max-width: 100%; height: auto; margin: 6px auto 14px; } .scroll { overflow-x: auto; }
table { border-collapse: collapse; font-size: 0.9em; font-variant-numeric: tabular-nums; }
table.metrics { min-width: 60%; } table.metrics td { min-width: 5.5em; }
th, td { padding: 4px 8px; border-bottom: 1px solid #e3e6ea; text-align: right; vertical-align: top; }
table.metrics thead th { background: #f0f2f5; font-weight: 600; }
table.metrics th:first-child, table.facts th { text-align: left; white-space: nowrap; }
table.facts td { text-align: left; word-break: break-all; }
td.better { color: #17803a; } td.worse { color: #c62828; }
pre.command { white-space: pre-wrap; word-break: break-all; background: #f4f5f7; border: 1px solid #e3e6ea;
              padding: 8px 10px; font-size: 0.78em; }
.plotly-graph-div { border: 1px solid #e3e6ea; margin-bottom: 12px; } footer { margin-top: 30px; color: #6b7280; font-size: 0.85em; }
"""


def _page(title: str, sections: List[str]) -> str:
    """The whole page: the style, plotly.js inlined from the installed package, the sections."""
    import datetime

    from plotly.offline import get_plotlyjs

    when = datetime.datetime.now().strftime("%Y-%m-%d %H:%M")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\"><title>{_e(title)}</title>"
            f"<style>{CSS}</style><script>{get_plotlyjs()}</script></head><body><main>"
            f"<h1>{_e(title)}</h1><p class=\"caption\">A CASA-SDF run report: its scores, where its mesh is right "
            "and wrong, and the diagnostics of SAUA and CALADT. One self-contained file; it loads nothing.</p>"
            + "".join(sections) + f"<footer>Written by casa report run on {when}.</footer></main></body></html>\n")
