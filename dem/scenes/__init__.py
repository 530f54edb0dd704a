"""Scenes of the DEM: packings, the sandbox shortening experiment and the
biaxial test that calibrates the materials.

``SCENES`` maps the scene names accepted by ``dem run`` to their modules.
"""
from . import biaxial, sandbox

SCENES = {"sandbox": sandbox, "biaxial": biaxial}

__all__ = ["SCENES", "sandbox", "biaxial"]
