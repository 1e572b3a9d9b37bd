"""Geometry: 9D transforms, camera lift/project, sampling, Procrustes solvers, the fit score."""
