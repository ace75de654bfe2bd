"""How close the cheaper xi evaluations are to the paper's exact per-sample xi(x), on a TRAINED field.

    .venv/bin/python bench/caladt_agreement.py --load-config RUN/config.yml [--images 8] [--rays 2048]

Loads a trained casa run (any: the CALADT knobs are set here: lambda_H = 1, alpha_H = 2, the gate
fully open, the curvature signal), samples rays of training images with the model's own NeuS
sampler, and evaluates Psi_H = 1 + xi^2 on the SAME samples with xi-points per-sample (exact),
lattice and per-ray. Reports, over the near-surface samples (|f| < band), the median (and 90th
percentile) relative error of Psi_H against the exact one, and the same on the samples whose
exact xi > 0.5 (curved and thin parts, where the modulation matters).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from casa_plugin.experiments.benchmarks import machine


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--load-config", type=Path, required=True)
    parser.add_argument("--images", type=int, default=8)
    parser.add_argument("--rays", type=int, default=2048, help="rays per image")
    parser.add_argument("--resolutions", default="64,128,256", help="lattice resolutions to compare")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    import dataclasses

    import torch

    from nerfstudio.field_components.field_heads import FieldHeadNames

    from casa_plugin.ns.run_reader import load_run

    run = load_run(args.load_config, device="cpu")
    model, field = run.pipeline.model, run.pipeline.model.field
    cameras = run.pipeline.datamanager.train_dataset.cameras
    gen = torch.Generator().manual_seed(0)
    base_cfg = dataclasses.replace(field.caladt, lambda_h=1.0, alpha_h=2.0, signal="curvature", xi_points="per-sample")
    field.set_progress(1.0)
    aabb = model.scene_box.aabb
    bounds = (float(aabb.min()), float(aabb.max()))
    modes = [("per-sample", None), ("per-ray", None)] + [(f"lattice {r}", int(r)) for r in args.resolutions.split(",")]
    psi = {name: [] for name, _ in modes}
    sdfs = []
    step = len(cameras) // max(1, min(args.images, len(cameras)))
    for i in range(0, len(cameras), max(step, 1))[: args.images]:
        bundle = cameras.generate_rays(camera_indices=i, keep_shape=False)
        pick = torch.randperm(len(bundle), generator=gen)[: args.rays]
        rays = model.collider(bundle[pick]) if model.collider is not None else bundle[pick]
        with torch.no_grad():
            samples = model.sampler(rays, sdf_fn=field.get_sdf)
        for name, res in modes:
            xi_points = "lattice" if res else name
            cfg = dataclasses.replace(base_cfg, xi_points=xi_points, lattice_resolution=res or 128)
            field.configure_caladt(cfg, radius=field.caladt_radius, band=field.caladt_band, bounds=bounds)
            out = field.get_outputs(samples, return_alphas=True)
            inv_s = float(field.deviation_network.get_variance())
            psi[name].append((out["sharpness"].detach().reshape(-1) / inv_s))
            if name == "per-sample":
                sdfs.append(out[FieldHeadNames.SDF].detach().reshape(-1))
    sdf = torch.cat(sdfs)
    near = sdf.abs() < field.caladt_band
    exact = torch.cat(psi["per-sample"])
    curved = near & (exact > 1.25)  # exact xi > 0.5
    xi_exact = (exact[near] - 1.0).clamp_min(0).sqrt()
    quantiles = {f"p{q}": float(xi_exact.quantile(q / 100)) for q in (10, 25, 50, 75, 90)}
    report = {"config": str(args.load_config), "step": run.step, "near_surface_samples": int(near.sum()),
              "curved_samples": int(curved.sum()), "exact_xi_quantiles": quantiles, "modes": {}}
    print(f"machine: {machine()}")
    print(f"{args.load_config}: step {run.step}, {int(near.sum())} near-surface samples ({int(curved.sum())} with xi > 0.5)")
    print("exact xi on near-surface samples: " + ", ".join(f"{k} {v:.3f}" for k, v in quantiles.items()))
    for name, _ in modes[1:]:
        rel = (torch.cat(psi[name]) - exact).abs() / exact
        r_near, r_curved = rel[near], rel[curved]
        rec = {"median_rel_error": float(r_near.median()), "p90_rel_error": float(r_near.quantile(0.9)),
               "median_rel_error_curved": float(r_curved.median()) if curved.any() else None,
               "p90_rel_error_curved": float(r_curved.quantile(0.9)) if curved.any() else None}
        report["modes"][name] = rec
        print(f"{name:12s} Psi_H relative error vs per-sample: median {rec['median_rel_error']:.4f}, "
              f"p90 {rec['p90_rel_error']:.4f}; on xi > 0.5: median {rec['median_rel_error_curved']:.4f}, "
              f"p90 {rec['p90_rel_error_curved']:.4f}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
