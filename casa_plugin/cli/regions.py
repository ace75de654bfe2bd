"""``casa regions fit``: curvature thresholds of the region-aware evaluation, pooled over GT meshes.

    casa regions fit --gt scene1/gt_mesh.ply scene2/gt_mesh.ply --output thresholds.json

Per GT mesh: mean-curvature magnitude |H| per vertex (cotangent Laplacian, projected on the
vertex normal), normalised by the scene's bounding-box diagonal (kappa = |H| L, so the
thresholds do not depend on each scene's unit or scale), one score per triangle (mean of its
vertices). The area-weighted scores of all scenes are pooled: planar = the lowest
``--planar-percent`` (75) of the area, high-frequency = the top ``--high-percent`` (10),
transitional = the rest. ``casa eval --regions thresholds.json`` applies them.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("regions", help="region-aware evaluation: fit GT curvature thresholds",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="regions_command", metavar="ACTION")
    sub.required = True
    fit = sub.add_parser("fit", help="pooled area-weighted curvature thresholds over GT meshes",
                         description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    fit.add_argument("--gt", type=Path, nargs="+", required=True, help="GT meshes (metric frame)")
    fit.add_argument("--output", type=Path, required=True, help="thresholds JSON")
    fit.add_argument("--planar-percent", type=float, default=75.0, help="area share of planar (default: %(default)s)")
    fit.add_argument("--high-percent", type=float, default=10.0,
                     help="area share of high-frequency (default: %(default)s)")
    fit.set_defaults(func=run)
    p.set_defaults(func=run)


def run(args) -> int:
    import numpy as np

    from casa_plugin.cli import CasaError
    from casa_plugin.evaluation import regions as reg
    from casa_plugin.evaluation.meshes import MeshFileError, load_mesh

    if getattr(args, "regions_command", None) != "fit":
        raise CasaError("usage: casa regions fit --gt GT [GT ...] --output thresholds.json")
    start = time.time()
    scores, areas, scenes = [], [], []
    for path in args.gt:
        try:
            v, f = load_mesh(path, "GT")
        except MeshFileError as err:
            raise CasaError(str(err)) from None
        if len(f) == 0:
            raise CasaError(f"GT mesh {path} has no faces")
        s, a = reg.triangle_scores(v, f)
        scores.append(s)
        areas.append(a)
        scenes.append({"gt": str(path), "num_faces": int(len(f)), "area_m2": float(a.sum()),
                       "scale_L": reg.scene_scale(v)})
        print(f"casa regions: {path}: {len(f)} faces, {a.sum():.2f} m^2")
    try:
        thresholds = reg.fit_thresholds(scores, areas, args.planar_percent, args.high_percent)
    except ValueError as err:
        raise CasaError(str(err)) from err
    pooled = reg.area_fractions(reg.label_triangles(np.concatenate(scores), thresholds), np.concatenate(areas))
    for scene, s, a in zip(scenes, scores, areas):
        scene["area_fractions"] = reg.area_fractions(reg.label_triangles(s, thresholds), a)
    out = {
        "thresholds": thresholds,
        "planar_percent": args.planar_percent,
        "high_frequency_percent": args.high_percent,
        "score": "triangle mean of kappa_i = |H_i| * L; |H_i| = |K_i . n_i| / 2, K_i the cotangent Laplacian "
                 "(barycentric areas) at the merged vertices, n_i the area-weighted normal, L the bbox diagonal",
        "pooled_area_fractions": pooled,
        "scenes": scenes,
        "seconds": round(time.time() - start, 2),
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(out, indent=2))
    print(f"casa regions: planar <= {thresholds['planar_max']:.4g} < transitional <= "
          f"{thresholds['high_frequency_min']:.4g} < high-frequency; pooled area shares "
          + ", ".join(f"{k} {100 * v:.1f}%" for k, v in pooled.items()))
    print(f"casa regions: wrote {args.output}")
    return 0
