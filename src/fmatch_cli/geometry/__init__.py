"""Geometry on point sets and meshes: graphs, sampling, rigid registration, canonical pose, deformation."""
