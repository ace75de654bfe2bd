"""Reading the meshes that are evaluated: a predicted mesh or point cloud and a GT mesh, refused with
one line when the file is missing, unreadable or broken (``casa eval``, ``casa regions``)."""

from __future__ import annotations

from pathlib import Path


class MeshFileError(ValueError):
    """A mesh file that cannot be evaluated; the message names the file and what is wrong."""


def load_mesh(path: Path, role: str):
    """(vertices (V,3) float64, faces (F,3) int64) of a mesh or point-cloud file, checked: it exists and
    parses, has vertices, finite coordinates and faces that index them; vertices no face uses are dropped
    from a mesh (a point cloud keeps all). ``role`` names it in the messages ("predicted", "GT")."""
    import numpy as np
    import trimesh

    if not path.is_file():
        raise MeshFileError(f"{role} mesh {path} does not exist")
    try:
        # no force="mesh": that turns a vertices-only PLY (a point cloud) into an empty mesh
        geom = trimesh.load(path, process=False)
        if isinstance(geom, trimesh.Scene):
            geom = geom.dump(concatenate=True) if geom.geometry else trimesh.Trimesh()
    except Exception as err:  # noqa: BLE001 - any parse failure is the user's file
        raise MeshFileError(f"cannot read {role} mesh {path}: {err}") from err
    vertices = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(geom, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    if len(vertices) == 0:
        raise MeshFileError(f"{role} mesh {path} has no vertices")
    if not np.all(np.isfinite(vertices)):
        raise MeshFileError(f"{role} mesh {path} has NaN/Inf vertices")
    if len(faces):
        if faces.min() < 0 or faces.max() >= len(vertices):
            raise MeshFileError(f"{role} mesh {path} has faces indexing missing vertices")
        # a mesh is its surface: vertices no face uses are not part of it (a point cloud keeps all)
        from casa_plugin.geometry.tsdf import remove_unreferenced

        vertices, faces = remove_unreferenced(vertices, faces)
    return vertices, faces
