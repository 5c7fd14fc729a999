"""Geometry kernels: signed distance to primitives, robot clearance, the anchor spline."""
