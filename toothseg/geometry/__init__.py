"""Mesh geometry: topology, Laplacian and curvature, repair into a disk."""
