"""Geometry on numpy arrays: frames and transforms, the camera view, mesh extraction (marching cubes),
z-buffer rasterisation and TSDF fusion. No nerfstudio, no file formats beyond what a mesh needs."""
