"""The paper's sharpness figure: the extracted mesh coloured by the NeuS sharpness s(x).

For every mesh vertex x (on the zero level set, so inside CALADT's near-surface band):
s(x) = inv_s * Psi_H(x, tau) with tau from the checkpoint's step, the same computation the
field uses in training (``CaladtSDFField.caladt_terms``, exact: |H_est| at every vertex); for a
model without CALADT s(x) = inv_s everywhere. Writes a vertex-coloured PLY in the metric GT
frame, a PNG (top-down and oblique views with a colour bar) and a JSON summary.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Dict

import numpy as np
import torch


def vertex_sharpness(model, vertices_field: np.ndarray, chunk: int = 50_000) -> np.ndarray:
    """s(x) at field-frame points (V,3) for a loaded casa model."""
    field = model.field
    device = next(model.parameters()).device
    inv_s = float(field.deviation_network.get_variance().item())
    if not hasattr(field, "modulation_active") or not field.modulation_active or field.caladt.signal == "angmf":
        # no CALADT, gate closed, or a per-pixel signal that has no meaning at a 3D vertex
        return np.full(len(vertices_field), inv_s)
    out = []
    for start in range(0, len(vertices_field), chunk):
        x = torch.as_tensor(vertices_field[start:start + chunk], dtype=torch.float32, device=device)
        normals = field.normals_no_graph(x)
        with torch.no_grad():
            sdf = field.forward_geonetwork(x)[:, 0]
        psi, _ = field.caladt_terms(x, sdf, normals, exact=True)  # the field's own computation, per vertex
        out.append((inv_s * psi).cpu().numpy())
    return np.concatenate(out)


def sharpness_report(config_path: Path, output: Path, resolution: int = 256, device=None) -> Dict:
    """Write ``output`` (.png) plus ``.ply`` and ``.json`` beside it; returns the summary."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import trimesh

    from casa_plugin.ns.extraction import extract_run_mesh
    from casa_plugin.geometry.coordinate_frames import apply_transform
    from casa_plugin.ns.run_reader import load_run

    run = load_run(config_path, device=device)
    mesh = extract_run_mesh(run, resolution, frame="field", verbose=False)
    if len(mesh.faces) == 0:
        raise ValueError("the zero level set is empty: nothing to colour")
    s = vertex_sharpness(run.pipeline.model, np.asarray(mesh.vertices))
    inv_s = float(run.pipeline.model.field.deviation_network.get_variance().item())
    verts_gt = apply_transform(run.field_to_gt, np.asarray(mesh.vertices))
    lo, hi = inv_s, max(float(s.max()), inv_s * 1.0001)
    colours = (plt.get_cmap("turbo")((s - lo) / (hi - lo))[:, :3] * 255).astype(np.uint8)
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(verts_gt, np.asarray(mesh.faces), vertex_colors=colours, process=False).export(
        output.with_suffix(".ply"))

    fig, axes = plt.subplots(1, 2, figsize=(12, 5.5))
    order = np.argsort(verts_gt[:, 2])  # draw low points first (top-down view)
    step = max(1, len(order) // 200_000)
    sel = order[::step]
    views = [("top-down (x, y)", verts_gt[sel, 0], verts_gt[sel, 1]),
             ("oblique", verts_gt[sel, 0] - 0.5 * verts_gt[sel, 1], verts_gt[sel, 2] + 0.3 * verts_gt[sel, 1])]
    for ax, (title, u, v) in zip(axes, views):
        sc = ax.scatter(u, v, c=s[sel], cmap="turbo", vmin=lo, vmax=hi, s=0.3, linewidths=0)
        ax.set_title(title)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(sc, ax=axes, label="NeuS sharpness s(x) = inv_s * Psi_H")
    fig.suptitle(f"{config_path.parent.name}: step {run.step}, gate g = "
                 f"{getattr(run.pipeline.model.field, 'gate', 0.0):.2f}, inv_s = {inv_s:.1f}")
    fig.savefig(output, dpi=120)
    plt.close(fig)
    summary = {"config": str(config_path), "step": run.step, "inv_s": inv_s, "s_min": float(s.min()),
               "s_max": float(s.max()), "s_mean": float(s.mean()), "psi_max": float(s.max() / inv_s),
               "num_vertices": int(len(s)), "png": str(output), "ply": str(output.with_suffix(".ply")),
               "frame": "metric GT frame"}
    output.with_suffix(".json").write_text(json.dumps(summary, indent=2))
    return summary
