"""``casa eval``: a mesh against its ground truth, with the field's ScanNet or Replica protocol.

    casa eval --mesh mesh.ply --gt gt_mesh.ply --data DATA --protocol scannet --output metrics.json
    casa eval --mesh mesh.ply --gt gt_mesh.ply --data DATA --protocol replica --cull frustum \\
              --regions thresholds.json --error-map errors/ --output metrics.json

Protocols (details in ``casa_plugin/evaluation/protocols.py``):
  scannet  mesh vertices, voxel-down-sampled at 0.02 m; Acc, Comp, Prec, Recall, F-score.
  replica  GT oriented-bbox frame, prediction cropped to the GT box x1.05, 200k surface samples
           per mesh (fixed, recorded seed); the five metrics, Chamfer-L1 and normal consistency.
Culling (training cameras of --data): none, frustum, frustum-depth (also hidden behind the
sensor depth of every view), refuse (render + TSDF re-fusion, MonoSDF's ScanNet protocol).
Default: the protocol's own (scannet: refuse, replica: frustum) when --data is given, else none.
Meshes are expected in the metric GT frame; a mesh evidently in the normalised frame is refused
unless --mesh-frame normalized --data DIR says how to map it (worldtogt).
Vertices that no face uses are dropped (a point cloud without faces is used as it is; the
scannet protocol accepts one).
Writes the JSON (--output) and a markdown table row (same name, .md), and prints the row.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

CULL_MODES = ["none", "frustum", "frustum-depth", "refuse"]
DEFAULT_CULL = {"scannet": "refuse", "replica": "frustum"}


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("eval", help="evaluate a mesh against the GT (ScanNet / Replica protocols)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mesh", type=Path, required=True, help="predicted mesh (.ply/.obj), metric GT frame")
    p.add_argument("--gt", type=Path, required=True, help="ground-truth mesh, metric GT frame")
    p.add_argument("--data", type=Path, default=None, help="sdfstudio-layout dataset: training cameras and worldtogt")
    p.add_argument("--protocol", choices=["scannet", "replica"], required=True)
    p.add_argument("--threshold", type=float, default=0.05, help="F-score distance threshold, m (default: %(default)s)")
    p.add_argument("--cull", choices=CULL_MODES, default=None,
                   help="culling of the prediction (default: scannet refuse / replica frustum with --data, else none)")
    p.add_argument("--cull-gt", action="store_true",
                   help="apply the same culling to the GT (for GT meshes that include surfaces no camera saw)")
    p.add_argument("--depth-tolerance", type=float, default=0.05,
                   help="frustum-depth: metres behind the sensor depth still counted visible (default: %(default)s)")
    p.add_argument("--tsdf-voxel", type=float, default=0.01, help="refuse: voxel, m (default: %(default)s)")
    p.add_argument("--tsdf-trunc", type=float, default=0.03, help="refuse: truncation, m (default: %(default)s)")
    p.add_argument("--tsdf-depth-trunc", type=float, default=5.0, help="refuse: max depth, m (default: %(default)s)")
    p.add_argument("--tsdf-depth-read", choices=["bilinear", "nearest"], default="bilinear",
                   help="refuse: depth read per grid point; nearest = the reference's rule, bilinear (default) "
                        "avoids staircases when pixels are larger than voxels")
    p.add_argument("--render-scale", type=float, default=1.0,
                   help="refuse: render depth at this multiple of the training resolution (default: %(default)s)")
    p.add_argument("--downsample", type=float, default=0.02, help="scannet: vertex voxel size, m (default: %(default)s)")
    p.add_argument("--num-samples", type=int, default=200_000, help="replica: samples per mesh (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="replica: sampling seed (GT uses seed+1) (default: %(default)s)")
    p.add_argument("--regions", type=Path, default=None, help="thresholds.json from `casa regions fit`")
    p.add_argument("--parts", type=Path, default=None, metavar="NPZ",
                   help="per-face part labels of --gt (casa synth's gt_mesh_parts.npz: array 'thin', one bool per GT "
                        "face): recall / precision / F on the thin parts and on the rest")
    p.add_argument("--error-map", type=Path, default=None, metavar="OUT",
                   help="folder for error_map.ply / error_map.png (and regions.png with --regions)")
    p.add_argument("--mesh-frame", choices=["gt", "normalized"], default="gt",
                   help="frame of --mesh: gt (metric, default) or normalized (mapped with --data's worldtogt)")
    p.add_argument("--allow-external-paths", action="store_true",
                   help="accept --data files outside the dataset root (absolute or '..' paths in meta_data.json)")
    p.add_argument("--name", default=None, help="method name in the markdown row (default: the mesh file stem)")
    p.add_argument("--output", type=Path, required=True, help="metrics JSON (the .md row goes next to it)")
    p.set_defaults(func=run)


def load_mesh(path: Path, role: str):
    """:func:`casa_plugin.evaluation.meshes.load_mesh`, its refusal as a CasaError."""
    from casa_plugin.cli import CasaError
    from casa_plugin.evaluation.meshes import MeshFileError, load_mesh as read_mesh

    try:
        return read_mesh(path, role)
    except MeshFileError as err:
        raise CasaError(str(err)) from None


def check_parameters(args) -> None:
    """Refuse numeric flags that are not finite or out of range (one line each)."""
    import math

    from casa_plugin.cli import CasaError

    positive = {"--threshold": args.threshold, "--downsample": args.downsample, "--num-samples": args.num_samples,
                "--tsdf-voxel": args.tsdf_voxel, "--tsdf-trunc": args.tsdf_trunc,
                "--tsdf-depth-trunc": args.tsdf_depth_trunc, "--render-scale": args.render_scale}
    for flag, value in positive.items():
        if not (math.isfinite(value) and value > 0):
            raise CasaError(f"{flag} must be a finite number > 0, got {value}")
    if not (math.isfinite(args.depth_tolerance) and args.depth_tolerance >= 0):
        raise CasaError(f"--depth-tolerance must be a finite number >= 0, got {args.depth_tolerance}")


def run(args) -> int:
    import numpy as np

    from casa_plugin.cli import CasaError
    from casa_plugin.evaluation import culling
    from casa_plugin.evaluation.protocols import (FrameError, check_mesh_frame, cull_mesh, evaluate_meshes,
                                             markdown_row)

    check_parameters(args)
    timings = {}
    t0 = time.time()
    pred_v, pred_f = load_mesh(args.mesh, "predicted")
    gt_v, gt_f = load_mesh(args.gt, "GT")
    if args.protocol == "replica" and (len(pred_f) == 0 or len(gt_f) == 0):
        raise CasaError("the replica protocol samples surfaces: both meshes need faces")
    if (args.regions or args.error_map or args.parts) and len(gt_f) == 0:
        raise CasaError("--regions / --error-map / --parts need a GT mesh with faces")
    gt_face_parts = _load_parts(args.parts, len(gt_f)) if args.parts is not None else None
    timings["load_s"] = round(time.time() - t0, 2)

    views, worldtogt = None, None
    if args.data is not None:
        try:
            views, worldtogt = culling.load_views(args.data, allow_external_paths=args.allow_external_paths)
        except (FileNotFoundError, ValueError, KeyError) as err:
            raise CasaError(f"--data {args.data}: {err}") from err
    try:
        pred_v, frame_info = check_mesh_frame(pred_v, gt_v, args.mesh_frame, worldtogt)
    except FrameError as err:
        raise CasaError(str(err)) from err

    notes = []
    for warning in frame_info.get("warnings", []):
        print(f"casa eval: warning: {warning}")
        notes.append(f"warning: {warning}")
    diagonal = float(np.linalg.norm(np.ptp(gt_v, axis=0)))
    if args.threshold > diagonal:
        warning = (f"--threshold {args.threshold} m exceeds the GT's bounding-box diagonal ({diagonal:.3g} m): every "
                   "point counts as a match (metres expected; the protocols use 0.05)")
        print(f"casa eval: warning: {warning}")
        notes.append(f"warning: {warning}")
    cull = args.cull
    if cull is None:
        cull = DEFAULT_CULL[args.protocol] if views is not None else "none"
        if views is None:
            notes.append(f"no --data: no culling (the reference {args.protocol} protocol culls with "
                         f"'{DEFAULT_CULL[args.protocol]}')")
    if cull != "none" and views is None:
        raise CasaError(f"--cull {cull} needs --data DIR (the training cameras)")
    for note in notes:
        print(f"casa eval: note: {note}")

    t0 = time.time()
    render_views = None
    if cull == "refuse" and args.render_scale != 1.0:
        try:
            render_views, _ = culling.load_views(args.data, scale=args.render_scale,
                                                 allow_external_paths=args.allow_external_paths)
        except ValueError as err:
            raise CasaError(f"--render-scale {args.render_scale}: {err}") from err
    cull_kwargs = dict(depth_tolerance=args.depth_tolerance, voxel=args.tsdf_voxel, trunc=args.tsdf_trunc,
                       depth_trunc=args.tsdf_depth_trunc, render_views=render_views,
                       interpolation=args.tsdf_depth_read)
    try:
        pred_v, pred_f, cull_stats = cull_mesh(pred_v, pred_f, views, cull, **cull_kwargs)
        gt_cull_stats = None
        if args.cull_gt and cull != "none":
            gt_v, gt_f, gt_cull_stats = cull_mesh(gt_v, gt_f, views, cull, **cull_kwargs)
    except ValueError as err:
        raise CasaError(str(err)) from err
    if cull == "refuse":
        cull_stats["render_scale"] = args.render_scale
    timings["cull_s"] = round(time.time() - t0, 2)
    print(f"casa eval: culling '{cull}': {cull_stats.get('faces_after', len(pred_f))} faces kept "
          f"(of {cull_stats.get('faces_before', len(pred_f))})")

    thresholds = None
    if args.regions is not None:
        try:
            fit = json.loads(args.regions.read_text())
            thresholds = {key: float(fit["thresholds"][key]) for key in ("planar_max", "high_frequency_min")}
        except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
            raise CasaError(f"--regions {args.regions}: not a `casa regions fit` output ({err})") from err

    t0 = time.time()
    try:
        metrics, points, regions = evaluate_meshes(pred_v, pred_f, gt_v, gt_f, args.protocol, args.threshold,
                                                   seed=args.seed, num_samples=args.num_samples,
                                                   downsample=args.downsample, region_thresholds=thresholds,
                                                   gt_face_parts=gt_face_parts)
    except ValueError as err:
        raise CasaError(str(err)) from err
    timings["metrics_s"] = round(time.time() - t0, 2)

    result = {
        "protocol": args.protocol,
        "metrics": metrics,
        "parameters": {"threshold": args.threshold, "cull": cull, "cull_gt": args.cull_gt,
                       "mesh_frame": args.mesh_frame},
        "culling": cull_stats,
        "frame": frame_info,
        "inputs": {"mesh": str(args.mesh), "gt": str(args.gt), "data": str(args.data) if args.data else None},
        "notes": notes,
    }
    if args.protocol == "scannet":
        result["parameters"]["downsample_voxel"] = args.downsample
        result["seed"] = None
    else:
        result["parameters"].update({"num_samples": args.num_samples, "crop_scale": 1.05,
                                     "seed_pred": args.seed, "seed_gt": args.seed + 1})
        result["seed"] = args.seed
        result["notes"].append("the reference Replica script samples without a seed; casa eval samples with "
                               f"seed {args.seed} (prediction) and {args.seed + 1} (GT)")
    if gt_cull_stats is not None:
        result["culling_gt"] = gt_cull_stats
    if regions is not None and regions["metrics"] is not None:
        result["regions"] = regions["metrics"]
        result["region_thresholds"] = {"file": str(args.regions), **thresholds}
    if regions is not None and regions["parts"] is not None:
        result["parts"] = regions["parts"]
        result["parts_file"] = str(args.parts)

    if args.error_map is not None:
        from casa_plugin.evaluation.errormap import write_error_map
        from casa_plugin.core.metrics import nearest_distances

        t0 = time.time()
        d_vertices = nearest_distances(gt_v, points.pred)
        result["error_map"] = write_error_map(
            args.error_map, gt_v, gt_f, d_vertices, cap=args.threshold,
            face_labels=None if regions is None else regions["face_labels"],
            fractions=None if regions is None else regions["fractions"],
            title=f"{args.mesh.name}: completeness error ({args.protocol} protocol)")
        timings["error_map_s"] = round(time.time() - t0, 2)

    result["timings"] = timings
    result["machine"] = {"platform": platform.platform(), "processor": platform.processor() or platform.machine()}
    name = args.name or args.mesh.stem
    header, row = markdown_row(name, metrics)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(result, indent=2, default=_json_default))
    md = args.output.with_suffix(".md")
    md.write_text(f"{header}\n{row}\n")
    m = metrics
    extra = f", Chamfer-L1 {m['chamfer_l1']:.4f}, NC {m['nc']:.4f}" if args.protocol == "replica" else ""
    print(f"casa eval: {args.protocol} protocol, threshold {args.threshold} m{extra}")
    for kind in ("metrics", "parts"):
        for rname, r in ((regions or {}).get(kind) or {}).items():
            f = "n/a" if r["fscore"] is None else f"{r['fscore']:.3f}"
            recall = "n/a" if r["recall"] is None else f"{r['recall']:.3f}"
            print(f"  {rname:>15}: F {f}, recall {recall} ({100 * r['area_fraction']:.1f}% of GT area)")
    print(header)
    print(row)
    print(f"casa eval: wrote {args.output} and {md}")
    return 0


def _load_parts(path: Path, num_gt_faces: int):
    """The (F_gt,) bool thin-part labels of ``--parts``; a wrong file or face count is a clear error."""
    import numpy as np

    from casa_plugin.cli import CasaError

    try:
        with np.load(path, allow_pickle=False) as parts:
            thin = np.asarray(parts["thin"])
    except (OSError, ValueError, KeyError) as err:
        raise CasaError(f"--parts {path}: not a part-label file with an array 'thin' ({err}); casa synth writes "
                        "gt_mesh_parts.npz beside gt_mesh.ply") from err
    if thin.dtype != bool or thin.shape != (num_gt_faces,):
        raise CasaError(f"--parts {path}: 'thin' is {thin.dtype} {thin.shape}, expected one bool per GT face "
                        f"({num_gt_faces}): labels of another GT mesh?")
    return thin


def _json_default(obj):
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj)}")
