"""Registry of strain methods.

Each method is a module with

* ``NAME``: the method's name (``"fem"``, ``"fd"``, ``"lsq"``),
* ``DESCRIPTION``: one line,
* ``OPTIONS``: a tuple of :class:`Option` (name, default, type, description),
* ``STAGES``: the names of its stages, in order; ``compute`` calls
  ``on_stage(name)`` as each one ends (one line per stage, nothing half-built
  is kept when the call raises),
* ``compute(X, x, *, radius, fields, on_stage, **options) -> MethodOutput``, where ``X``
  and ``x`` are the paired reference and current positions ``(N, 2)`` float64
  (validated, in ascending id order; methods sort spatially themselves where it
  pays), and ``options`` are validated and
  complete (defaults filled in).

The method returns the displacement gradient per particle; the strain
measures are evaluated by :mod:`fem_strain.measures`, never by the method.
Modules are imported lazily so that a method nobody asked for costs nothing.
"""
from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import InputError

__all__ = ["Option", "MethodOutput", "get_method", "method_names", "validate_options", "describe_methods",
           "MAX_INT_OPTION", "DEFAULT_METHOD", "no_stage", "stages"]

#: the method of every entry point (compute_strain, the CLI, the service) when none is given
DEFAULT_METHOD = "fem"

#: Largest magnitude of an integer option (counts: neighbours, grid nodes per axis). Far above any useful
#: value, far below int64, so that no kernel ever sees a number it cannot type (numba TypingError).
MAX_INT_OPTION = 2**31 - 1

_MODULES = {"fem": "fem_strain.methods.fem", "fd": "fem_strain.methods.fd", "lsq": "fem_strain.methods.lsq"}


@dataclass(frozen=True)
class Option:
    """A keyword option of a method, with its default and a validator."""

    name: str
    default: Any
    type: type
    description: str
    choices: tuple | None = None
    #: ``check(value) -> str | None``: a message saying why the value is bad.
    check: Callable[[Any], str | None] | None = None
    allow_none: bool = False

    def validate(self, value, method: str):
        if value is None:
            if self.allow_none:
                return None
            raise InputError(f"option {self.name!r} of method {method!r} must not be None")
        try:
            if self.type is bool:
                if isinstance(value, str):
                    low = value.strip().lower()
                    if low not in ("true", "false", "1", "0", "yes", "no"):
                        raise ValueError
                    value = low in ("true", "1", "yes")
                elif not isinstance(value, (bool, np.bool_, int)):
                    raise ValueError
                else:
                    value = bool(value)
            elif self.type is int:
                if isinstance(value, float) and not float(value).is_integer():
                    raise ValueError
                if isinstance(value, bool):
                    raise ValueError
                value = int(value)
                _check_int_range(value, self.name, method)
            elif self.type is float:
                if isinstance(value, bool):
                    raise ValueError
                value = float(value)
                if not np.isfinite(value):
                    raise ValueError
            elif self.type is tuple:
                if isinstance(value, str):
                    value = tuple(int(v) for v in value.replace("x", ",").split(",") if v.strip())
                else:
                    value = tuple(int(v) for v in value)
                for v in value:
                    _check_int_range(v, self.name, method)
            else:
                value = self.type(value)
        except InputError:
            raise
        except (TypeError, ValueError, OverflowError):
            raise InputError(
                f"option {self.name!r} of method {method!r} must be a finite {self.type.__name__}, got {_short(value)}"
            ) from None
        if self.choices is not None and value not in self.choices:
            raise InputError(
                f"option {self.name!r} of method {method!r} must be one of {', '.join(map(str, self.choices))}; got {value!r}"
            )
        if self.check is not None:
            msg = self.check(value)
            if msg:
                raise InputError(f"option {self.name!r} of method {method!r}: {msg}; got {value!r}")
        return value


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:60] + f"... ({len(text)} characters)"


def _check_int_range(value: int, name: str, method: str) -> None:
    if not -MAX_INT_OPTION <= value <= MAX_INT_OPTION:
        raise InputError(f"option {name!r} of method {method!r} must be an integer between {-MAX_INT_OPTION} and "
                         f"{MAX_INT_OPTION}; got {_short(value)}")


def positive(v):
    return None if v > 0 else "must be > 0"


def at_least(n):
    return lambda v: None if v >= n else f"must be >= {n}"


@dataclass
class MethodOutput:
    """What a method hands back, in the (sorted, paired) particle order.

    H: (N, 2, 2) displacement gradient per particle (NaN where flagged invalid).
    flags: {name: (N,) bool} problem flags; particles with any flag set in
        ``invalid_flags`` get NaN fields.
    extra: per-particle method fields that are not functions of H (e.g. d2min).
    element: per-triangle data for FEM: {"H": (M, 2, 2), "area": (M,), "flags": {...}}.
    mesh: (M, 3) triangles (particle indices in the same order) for FEM.
    grid: FD grid arrays.
    """

    H: np.ndarray
    flags: dict[str, np.ndarray]
    invalid_flags: tuple[str, ...] = ()
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    element: dict | None = None
    triangles: np.ndarray | None = None
    grid: dict | None = None
    timings: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)


def no_stage(name: str) -> None:
    """The default ``on_stage`` hook: does nothing."""


def stages(method: str) -> tuple[str, ...]:
    """The stage names ``compute_strain(..., method, on_stage=)`` reports, in order."""
    return ("pairing",) + tuple(get_method(method).STAGES) + ("measures",)


def method_names() -> tuple[str, ...]:
    return tuple(_MODULES)


def get_method(name: str):
    """The method module for ``name``; InputError listing the valid names."""
    if not isinstance(name, str) or name not in _MODULES:
        raise InputError(f"unknown method {name!r}; valid methods: {', '.join(_MODULES)}")
    try:
        return importlib.import_module(_MODULES[name])
    except ModuleNotFoundError as e:  # a method not built yet
        if e.name == _MODULES[name]:
            raise InputError(f"method {name!r} is not available in this installation") from e
        raise


def validate_options(name: str, options: dict) -> dict:
    """Complete and check ``options`` for method ``name`` (defaults filled in)."""
    mod = get_method(name)
    spec = {o.name: o for o in mod.OPTIONS}
    unknown = sorted(set(options) - set(spec))
    if unknown:
        valid = ", ".join(f"{o.name}={o.default!r}" for o in mod.OPTIONS) or "(none)"
        raise InputError(f"unknown option(s) {', '.join(map(repr, unknown))} for method {name!r}; valid options: {valid}")
    out = {}
    for o in mod.OPTIONS:
        out[o.name] = o.validate(options[o.name], name) if o.name in options else o.default
    return out


def describe_methods() -> list[dict]:
    """Methods, their options and fields, generated from the code (for CLIs and /v1/methods)."""
    from ..measures import DEFAULT_FIELDS, public_fields

    out = []
    for name in _MODULES:
        try:
            mod = get_method(name)
        except InputError:
            continue
        out.append(
            {
                "name": name,
                "description": mod.DESCRIPTION,
                "options": [
                    {
                        "name": o.name,
                        "default": list(o.default) if isinstance(o.default, tuple) else o.default,
                        "type": o.type.__name__,
                        "description": o.description,
                        **({"choices": list(o.choices)} if o.choices else {}),
                    }
                    for o in mod.OPTIONS
                ],
                "fields": public_fields(name),
                "default_fields": list(DEFAULT_FIELDS),
            }
        )
    return out
