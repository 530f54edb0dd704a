"""Configuration of the scenes: the embedded defaults plus a user override.

``dem/defaults.toml`` (package data) holds every default.  A user TOML file
may override any subset of its keys; unknown keys and values of the wrong
type are refused with an :class:`~fem_strain.errors.InputError` naming the
key (``shortening.wall_speed: expected a number or "auto", got [1]``).  New
materials may be added under ``[materials.NAME]`` (fields of
:class:`dem.materials.Material`).
"""
from __future__ import annotations

import copy
import math
try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10 with the tomli backport
    import tomli as tomllib
from importlib import resources
from pathlib import Path

from fem_strain.errors import InputError

__all__ = ["default_config", "load_config", "merge_config", "validate_config"]

_MATERIAL_KEYS = {"density", "kn", "ks_ratio", "friction", "rolling_friction", "restitution",
                  "bond_normal_strength", "bond_shear_strength", "bond_kn", "bond_ks_ratio",
                  "residual_friction"}

# The sandbox's packing window (dem.scenes.sandbox.packing_window, where the settled solid fraction is
# measured) keeps this many of the largest radii from the walls, the base and the stack top: two diameters,
# so the wall and free-surface layering stays out.  Here because validate_config needs it too.
PACKING_MARGIN_RADII = 4.0


def default_config() -> dict:
    """The embedded defaults (a fresh deep copy)."""
    text = resources.files("dem").joinpath("defaults.toml").read_text(encoding="utf-8")
    return tomllib.loads(text)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def merge_config(base: dict, override: dict, where: str = "") -> dict:
    """Deep-merge ``override`` into a copy of ``base``; every key must exist in base
    (except new material tables) and keep its type (an int may replace a float)."""
    out = copy.deepcopy(base)
    for k, v in override.items():
        key = f"{where}.{k}" if where else str(k)
        if where == "materials" and k not in out:
            if not isinstance(v, dict):
                raise InputError(f"{key}: a material must be a table of properties")
            out[k] = {}
            bad = set(v) - _MATERIAL_KEYS
            if bad:
                raise InputError(f"{key}: unknown material properties {sorted(bad)}; "
                                 f"known: {sorted(_MATERIAL_KEYS)}")
            out[k] = copy.deepcopy(v)
            continue
        if k not in out:
            raise InputError(f"{key}: unknown configuration key (known here: {sorted(out)})")
        ref = out[k]
        if isinstance(ref, dict):
            if not isinstance(v, dict):
                raise InputError(f"{key}: expected a table, got {v!r}")
            if where == "materials":  # a material may set any known property
                bad = set(v) - _MATERIAL_KEYS
                if bad:
                    raise InputError(f"{key}: unknown material properties {sorted(bad)}")
                out[k].update(copy.deepcopy(v))
            else:
                out[k] = merge_config(ref, v, key)
        elif key == "shortening.wall_speed":
            out[k] = v
        elif _is_number(ref):
            if not _is_number(v):
                raise InputError(f"{key}: expected a number, got {v!r}")
            out[k] = type(ref)(v) if isinstance(ref, float) else v
        elif isinstance(ref, bool):
            if not isinstance(v, bool):
                raise InputError(f"{key}: expected true or false, got {v!r}")
            out[k] = v
        elif isinstance(ref, str):
            if not isinstance(v, str):
                raise InputError(f"{key}: expected a string, got {v!r}")
            out[k] = v
        elif isinstance(ref, list):
            if not isinstance(v, list):
                raise InputError(f"{key}: expected a list, got {v!r}")
            out[k] = copy.deepcopy(v)
        else:  # pragma: no cover - defaults only hold the types above
            out[k] = v
    return out


def _pos(cfg, sec, key, allow_zero=False):
    v = cfg[sec][key]
    ok = _is_number(v) and math.isfinite(v) and (v >= 0 if allow_zero else v > 0)
    if not ok:
        raise InputError(f"{sec}.{key}: must be a finite number {'>= 0' if allow_zero else '> 0'}, got {v!r}")
    return v


def validate_config(cfg: dict) -> dict:
    """Check ranges and cross-references; returns ``cfg`` unchanged."""
    sc = cfg["scene"]
    for k in ("scale", "box_length", "layer_thickness", "wedge_length", "radius_min",
              "radius_max"):
        _pos(cfg, "scene", k)
    _pos(cfg, "scene", "cohesion", allow_zero=True)
    _pos(cfg, "scene", "bond_break_stretch", allow_zero=True)
    if not isinstance(sc["seed"], int) or isinstance(sc["seed"], bool) or sc["seed"] < 0:
        raise InputError(f"scene.seed: must be an integer >= 0, got {sc['seed']!r}")
    if not 0 <= sc["wedge_slope_deg"] < 45:
        raise InputError(f"scene.wedge_slope_deg: must be in [0, 45), got {sc['wedge_slope_deg']!r}")
    if sc["radius_min"] > sc["radius_max"]:
        raise InputError("scene.radius_min must be <= scene.radius_max")
    if sc["wedge_length"] * sc["scale"] > sc["box_length"] * sc["scale"]:
        raise InputError("scene.wedge_length must be <= scene.box_length")
    bands = sc["band_materials"]
    if not bands or not all(isinstance(b, str) for b in bands):
        raise InputError("scene.band_materials: must be a non-empty list of material names")
    for b in bands + ["sand", "wall"]:
        if b not in cfg["materials"]:
            raise InputError(f"scene.band_materials: no material {b!r} in [materials] "
                             f"(have {sorted(cfg['materials'])})")
    stack = len(bands) * sc["layer_thickness"] * sc["scale"]
    if stack < 4 * sc["radius_max"]:
        raise InputError(f"scene.scale={sc['scale']}: the layer stack ({stack * 100:.3g} cm) is "
                         f"thinner than two of the largest particles; use a larger scale")
    margin = 2 * PACKING_MARGIN_RADII * sc["radius_max"]
    if cfg["shortening"]["wall_speed"] == "auto" and stack < margin + 2 * sc["radius_max"]:
        # the automatic wall speed needs the settled pack's solid fraction, measured in the stack minus the
        # margins at its base and top: an empty window made it NaN and the run crash after settling, and a
        # window thinner than a grain holds too few centres (0.58-0.87 at scale 0.14, 0.81 at 0.16)
        smallest = (margin + 2 * sc["radius_max"]) / (len(bands) * sc["layer_thickness"])
        raise InputError(f"scene.scale={sc['scale']}: the automatic wall speed needs the settled solid "
                         f"fraction, measured in the layer stack ({stack * 100:.3g} cm) minus "
                         f"{margin / 2 * 100:.3g} cm at its base and at its top, which leaves less than one "
                         f"of the largest diameters ({2 * sc['radius_max'] * 100:.3g} cm) to measure in; "
                         f"use a scale of at least {math.ceil(smallest * 1000) / 1000:g} (0.25 is the test "
                         f"and demo size), or give the wall speed in m/s (--wall-speed, "
                         f"shortening.wall_speed)")
    for name, m in cfg["materials"].items():
        for k, v in m.items():
            if not _is_number(v) or math.isnan(v):
                raise InputError(f"materials.{name}.{k}: expected a number, got {v!r}")
    en = cfg["engine"]
    _pos(cfg, "engine", "dt_safety")
    if en["dt_safety"] > 2:
        raise InputError(f"engine.dt_safety: must be <= 2 (the stability limit), got {en['dt_safety']}")
    for k in ("local_damping", "loading_local_damping"):
        if not 0 <= en[k] < 1:
            raise InputError(f"engine.{k}: must be in [0, 1), got {en[k]!r}")
    _pos(cfg, "engine", "gravity", allow_zero=True)
    _pos(cfg, "engine", "friction_softening_slip", allow_zero=True)
    for k in ("ke_tol", "vmax_tol", "max_time", "compaction", "frictionless_ke_tol", "frictionless_vmax_tol"):
        _pos(cfg, "settle", k)
    _pos(cfg, "settle", "margin_diameters", allow_zero=True)
    _pos(cfg, "settle", "frictionless_kn", allow_zero=True)
    _pos(cfg, "settle", "stiffening_min_time", allow_zero=True)
    if not isinstance(cfg["settle"]["frictionless_first"], bool):
        raise InputError(f"settle.frictionless_first: must be true or false, got "
                         f"{cfg['settle']['frictionless_first']!r}")
    if not isinstance(cfg["settle"]["check_every_steps"], int) or cfg["settle"]["check_every_steps"] < 1:
        raise InputError("settle.check_every_steps: must be an integer >= 1")
    sh = cfg["shortening"]
    _pos(cfg, "shortening", "shortening", allow_zero=True)
    _pos(cfg, "shortening", "snapshot_every")
    _pos(cfg, "shortening", "target_inertial_number")
    _pos(cfg, "shortening", "checkpoint_every_s")
    _pos(cfg, "shortening", "wall_force_window", allow_zero=True)
    if not isinstance(sh["chunk_steps"], int) or sh["chunk_steps"] < 1:
        raise InputError("shortening.chunk_steps: must be an integer >= 1")
    ws = sh["wall_speed"]
    if not (ws == "auto" or (_is_number(ws) and math.isfinite(ws) and ws > 0)):
        raise InputError(f'shortening.wall_speed: expected a number > 0 (m/s) or "auto", got {ws!r}')
    if sh["shortening"] * sc["scale"] >= sc["box_length"] * sc["scale"] - 4 * sc["radius_max"]:
        raise InputError("shortening.shortening: the wall would run through the box")
    _validate_biaxial(cfg)
    return cfg


def _validate_biaxial(cfg: dict) -> None:
    bx = cfg["biaxial"]
    for k in ("width", "height", "axial_strain", "target_inertial_number", "record_every_strain",
              "residual_from_strain", "smooth_strain", "servo_gain", "servo_max_speed_ratio",
              "stress_tolerance", "prep_ke_tol", "prep_max_wall_speed"):
        _pos(cfg, "biaxial", k)
    _pos(cfg, "biaxial", "servo_integral", allow_zero=True)
    _pos(cfg, "biaxial", "prep_kn", allow_zero=True)
    for k in ("servo_every_steps", "hold_steps", "prep_max_steps", "seed"):
        v = bx[k]
        if not isinstance(v, int) or isinstance(v, bool) or v < (0 if k == "seed" else 1):
            raise InputError(f"biaxial.{k}: must be an integer >= {0 if k == 'seed' else 1}, got {v!r}")
    if bx["material"] not in cfg["materials"] or bx["material"] == "wall":
        raise InputError(f"biaxial.material: no particle material {bx['material']!r} "
                         f"(have {sorted(k for k in cfg['materials'] if k != 'wall')})")
    s3 = bx["confining_stresses"]
    if not s3 or not all(_is_number(v) and math.isfinite(v) and v > 0 for v in s3):
        raise InputError(f"biaxial.confining_stresses: must be a non-empty list of stresses > 0 Pa, got {s3!r}")
    if not bx["axial_strain"] < 0.5:
        raise InputError(f"biaxial.axial_strain: must be < 0.5, got {bx['axial_strain']!r}")
    if not bx["residual_from_strain"] < bx["axial_strain"]:
        raise InputError("biaxial.residual_from_strain must be below biaxial.axial_strain "
                         "(the residual window would be empty)")
    if min(bx["width"], bx["height"]) < 8 * cfg["scene"]["radius_max"]:
        raise InputError("biaxial.width / height: the sample must be at least 4 of the largest "
                         "particles across")
    if not isinstance(bx["bonds"], bool):
        raise InputError(f"biaxial.bonds: must be true or false, got {bx['bonds']!r}")


def load_config(path=None, overrides: dict | None = None) -> dict:
    """Defaults, then the TOML file at ``path`` (if any), then ``overrides``; validated."""
    cfg = default_config()
    if path is not None:
        path = Path(path)
        try:
            user = tomllib.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputError(f"{path}: configuration file not found") from None
        except tomllib.TOMLDecodeError as e:
            raise InputError(f"{path}: not valid TOML ({e})") from None
        except UnicodeDecodeError as e:
            raise InputError(f"{path}: not a UTF-8 text file ({e})") from None
        try:
            cfg = merge_config(cfg, user)
        except InputError as e:
            raise InputError(f"{path}: {e}") from None
    if overrides:
        cfg = merge_config(cfg, overrides)
    return validate_config(cfg)
