"""Scenes of the DEM: packings and the sandbox shortening experiment.

``SCENES`` maps the scene names accepted by ``dem run`` to their modules.
"""
from . import sandbox

SCENES = {"sandbox": sandbox}

__all__ = ["SCENES", "sandbox"]
