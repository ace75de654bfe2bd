"""``casa extract-mesh``: the zero level set of a trained field, written in the metric GT frame.

    casa extract-mesh --load-config OUT/.../config.yml --resolution 256 --output mesh.ply

Block-wise marching cubes over the scene box (bounded memory at any resolution, CPU or GPU),
vertices mapped field frame -> data frame -> GT frame with the transforms the dataparser
recorded (``worldtogt``). A sidecar ``mesh.json`` records the frame, the checkpoint step and
whether training had finished. A field without a surface (its zero level set never crosses the
box) writes nothing and exits with status 4 (``casa_plugin.exit_codes.NO_SURFACE``), so scripts can tell that outcome
from a crash.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from casa_plugin.run_folder import MESH_FILE


def add_parser(subparsers) -> None:
    from casa_plugin.ns.extraction import BLOCK, FRAMES, LEVELS, RESOLUTION

    p = subparsers.add_parser("extract-mesh", help="extract the mesh of a trained run (metric GT frame)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--load-config", type=Path, required=True, help="config.yml of the run")
    p.add_argument("--step", type=int, default=None,
                   help="the checkpoint of this step (default: the newest readable one)")
    p.add_argument("--resolution", type=int, default=RESOLUTION, help="grid points per axis (default: %(default)s)")
    p.add_argument("--output", type=Path, required=True, help="output mesh (.ply)")
    p.add_argument("--block", type=int, default=BLOCK, help="cells per block edge; memory knob (default: %(default)s)")
    p.add_argument("--levels", type=int, default=LEVELS,
                   help="coarse-to-fine pyramid levels; 1 = dense grid (default: %(default)s)")
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    p.add_argument("--frame", choices=FRAMES, default=FRAMES[0],
                   help="gt = metric ground-truth frame (default); field = the normalised frame of the SDF")
    p.add_argument("--vertex-colors", action="store_true",
                   help="colour each vertex with the colour head, viewed along -normal (casa_plugin.ns.mesh_colors)")
    p.set_defaults(func=run)


def run(args) -> int:
    from casa_plugin.cli import CasaError
    from casa_plugin import exit_codes
    from casa_plugin.ns.checkpoint import CheckpointError
    from casa_plugin.ns.run_reader import load_run
    from casa_plugin.ns.extraction import extract_run_mesh

    from casa_plugin.cli.outputs import writable_file

    # imported before any work: trimesh catches every exception (KeyboardInterrupt too) while it imports its parts,
    # so a Ctrl-C / SIGTERM in the middle of that import would surface later as an unrelated TypeError
    import trimesh  # noqa: F401

    if args.resolution < 16:
        raise CasaError(f"--resolution {args.resolution} is too small (>= 16)")
    writable_file(args.output, "--output", MESH_FILE)
    try:
        loaded = load_run(args.load_config, device=args.device, step=args.step)
    except CheckpointError as err:
        raise CasaError(str(err)) from err
    print(f"casa extract-mesh: checkpoint {loaded.checkpoint} (step {loaded.step} of {loaded.max_num_iterations})")
    if not loaded.finished:
        print("casa extract-mesh: WARNING: training had not finished at this checkpoint")
    start = time.time()
    query_stats: dict = {}
    mesh = extract_run_mesh(loaded, args.resolution, block=args.block, frame=args.frame, levels=args.levels,
                            stats=query_stats, vertex_colors=args.vertex_colors)
    if len(mesh.faces) == 0:
        error = CasaError(f"the zero level set does not cross the scene box: the field at step {loaded.step} has "
                          "no surface, nothing to write (is the run trained? try a later checkpoint)")
        error.exit_code = exit_codes.NO_SURFACE
        raise error
    args.output.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.output.with_name(args.output.name + ".tmp")
    mesh.export(tmp, file_type="ply")
    tmp.replace(args.output)
    frame_text = "metric GT frame (worldtogt applied)" if args.frame == "gt" else "field (normalised) frame"
    info = {"mesh": str(args.output), "frame": args.frame, "frame_description": frame_text,
            "resolution": args.resolution, "checkpoint": str(loaded.checkpoint), "step": loaded.step,
            "max_num_iterations": loaded.max_num_iterations, "training_finished": loaded.finished,
            "num_vertices": int(len(mesh.vertices)), "num_faces": int(len(mesh.faces)),
            "field_to_gt": loaded.field_to_gt.tolist(), "seconds": round(time.time() - start, 2),
            "levels": args.levels, "sdf_queries": query_stats, "vertex_colors": args.vertex_colors}
    args.output.with_suffix(".json").write_text(json.dumps(info, indent=2))
    print(f"casa extract-mesh: wrote {args.output} ({len(mesh.vertices)} vertices, {len(mesh.faces)} faces) "
          f"in the {frame_text}")
    return 0
