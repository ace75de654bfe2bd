"""Does xi tell thin parts from planar ones on a TRAINED field? The paper's xi scale against ours.

    .venv/bin/python bench/xi_discrimination.py --load-config RUN/config.yml --data DATA [--points 4000]

For a trained casa run (casa-monosdf or casa-sdf: only its SDF is used) on `casa synth` data, samples points
on the GT surface of the thin parts and of the planar primitives (``gt_mesh_parts.npz``), moves each onto the
field's own zero level set (a few steps x <- x - f(x) n(x); a point that moves more than --max-move metres,
or stays farther than the band from the surface, is dropped: the field did not reconstruct it there), computes
|H_est| there as CALADT does (delta = 0.01 R) and xi = tanh(|H_est| L) for each scale of
``--pipeline.model.caladt.xi-scale``: ``radius`` (the paper's, L = R), ``metric`` (L = 4 cm) and ``quantile``
(L = 1 / the 0.9-quantile of |H_est| over the near-surface samples of training rays, as training's running
value settles to). Reports per scale the ROC AUC of xi for thin against planar points (0.5 = no
discrimination), and the median xi on each.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from casa_plugin.experiments.benchmarks import machine


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--load-config", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True, help="the casa synth dataset (gt_mesh_parts.npz)")
    parser.add_argument("--points", type=int, default=4000, help="GT points per class (default: %(default)s)")
    parser.add_argument("--max-move", type=float, default=0.02, help="metres (default: %(default)s)")
    parser.add_argument("--metric-length", type=float, default=0.04, help="metric scale L, metres")
    parser.add_argument("--quantile", type=float, default=0.9)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    import torch
    import trimesh

    from casa_plugin.core.caladt import BAND_M, DELTA_REL, curvature_proxy
    from casa_plugin.core.detection import roc_auc
    from casa_plugin.geometry.coordinate_frames import apply_transform
    from casa_plugin.ns.run_reader import load_run

    run = load_run(args.load_config, device="cpu")
    field = run.pipeline.model.field
    to_gt = run.field_to_gt
    metres_per_unit = float(np.cbrt(abs(np.linalg.det(to_gt[:3, :3]))))
    radius = float(json.loads((args.data / "meta_data.json").read_text())["scene_box"]["radius"])
    delta, band = DELTA_REL * radius, BAND_M / metres_per_unit

    def sdf(x):
        return field.forward_geonetwork(x)[:, 0]

    def normals(x):
        with torch.enable_grad():
            x = x.detach().requires_grad_(True)
            (grad,) = torch.autograd.grad(sdf(x).sum(), x)
        return torch.nn.functional.normalize(grad.detach(), dim=-1)

    def h_est(x):
        return curvature_proxy(x, normals(x), normals, delta)

    gt = trimesh.load(args.data / "gt_mesh.ply", process=False)
    parts = np.load(args.data / "gt_mesh_parts.npz", allow_pickle=False)
    kinds = np.asarray(parts["primitive_kinds"])[np.asarray(parts["face_primitive"])]
    classes = {"thin": np.asarray(parts["thin"], dtype=bool),
               "planar": (kinds == "planar") & ~np.asarray(parts["thin"], dtype=bool)}
    to_field = np.linalg.inv(to_gt)
    values, kept = {}, {}
    for name, faces in classes.items():
        sub = gt.submesh([np.flatnonzero(faces)], append=True)
        points, _ = trimesh.sample.sample_surface(sub, args.points, seed=0)
        x0 = torch.as_tensor(apply_transform(to_field, np.asarray(points)), dtype=torch.float32)
        x = x0.clone()
        for _ in range(5):
            with torch.no_grad():
                f = sdf(x)
            x = x - f[:, None] * normals(x)
        with torch.no_grad():
            ok = (sdf(x).abs() < band) & ((x - x0).norm(dim=-1) * metres_per_unit < args.max_move)
        kept[name] = float(ok.float().mean())
        values[name] = h_est(x[ok]).numpy()
    # the quantile scale's q: |H_est| over near-surface samples of training rays (4 images x 1024 rays)
    model, cameras = run.pipeline.model, run.pipeline.datamanager.train_dataset.cameras
    gen = torch.Generator().manual_seed(0)
    near_h = []
    for i in range(0, len(cameras), max(1, len(cameras) // 4))[:4]:
        bundle = cameras.generate_rays(camera_indices=i, keep_shape=False)
        rays = bundle[torch.randperm(len(bundle), generator=gen)[:1024]]
        rays = model.collider(rays) if model.collider is not None else rays
        with torch.no_grad():
            samples = model.sampler(rays, sdf_fn=field.get_sdf)
            pts = samples.frustums.get_start_positions().reshape(-1, 3)
            near = sdf(pts).abs() < band
        near_h.append(h_est(pts[near]))
    q = float(torch.quantile(torch.cat(near_h), args.quantile))
    scales = {"radius (paper)": radius, f"metric ({args.metric_length * 100:.0f} cm)": args.metric_length / metres_per_unit,
              f"quantile (p{args.quantile * 100:.0f} = {q:.1f})": 1.0 / q}
    report = {"config": str(args.load_config), "step": run.step, "points_kept": kept, "delta": delta, "scales": {}}
    print(f"machine: {machine()}")
    print(f"{args.load_config}: step {run.step}; GT points on the field's surface: "
          + ", ".join(f"{k} {v:.0%} of {args.points}" for k, v in kept.items()))
    print("| xi scale | ROC AUC thin vs planar | median xi planar | median xi thin |\n|---|---|---|---|")
    for label, length in scales.items():
        xi = {k: np.tanh(v * length) for k, v in values.items()}
        score = np.concatenate([xi["thin"], xi["planar"]])
        positive = np.concatenate([np.ones(len(xi["thin"]), bool), np.zeros(len(xi["planar"]), bool)])
        rec = {"auc": roc_auc(score, positive), "median_planar": float(np.median(xi["planar"])),
               "median_thin": float(np.median(xi["thin"])), "length": length}
        report["scales"][label] = rec
        print(f"| {label} | {rec['auc']:.3f} | {rec['median_planar']:.3f} | {rec['median_thin']:.3f} |")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
