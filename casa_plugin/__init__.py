"""CASA-SDF as a nerfstudio plugin.

Kept deliberately light: nerfstudio imports every plugin's entry points on every
``ns-train`` call, so nothing heavy (torch, nerfstudio, trimesh) is imported here.
"""

__version__ = "0.1.0"
