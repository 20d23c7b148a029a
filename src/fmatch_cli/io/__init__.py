"""Readers and validation of meshes, map and ground-truth files."""
