"""Manufactured deformations, particle layouts and error metrics for testing and benchmarking strain methods."""
from .deformations import DEFORMATIONS, Deformation, exact_fields, get_deformation
from .layouts import LAYOUTS, Layout, make_layout
from .errors import field_errors

__all__ = ["DEFORMATIONS", "Deformation", "exact_fields", "get_deformation", "LAYOUTS", "Layout", "make_layout", "field_errors"]
