"""Pydantic models of the HTTP edge only (responses, for validation of what we send and for /docs).

The strain response itself is encoded by :mod:`service.encode` for speed; its
model here documents the shape.
"""
from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class ErrorInfo(BaseModel):
    code: str = Field(description="stable machine-readable error code, e.g. 'unreadable_file'")
    message: str = Field(description="what went wrong and what to change, for a person")
    detail: Any = Field(None, description="structured context (upload, limit, validation errors) or null")


class ErrorResponse(BaseModel):
    """The one shape of every error response."""

    error: ErrorInfo


class StrainResponse(BaseModel):
    """JSON result of POST /v1/strain. Per-particle lists are in the order of ``ids``;
    NaN (a flagged particle without a value) is sent as ``null``; tensors are one
    ``[T11, T12, T21, T22]`` list per particle."""

    n_particles: int
    method: str
    options: dict[str, Any]
    fields: dict[str, list] = Field(description="field name -> per-particle values")
    ids: list[int]
    flags: dict[str, list[bool]] = Field(description="problem flags per particle (no_element, inverted, ...)")
    valid: list[bool]
    summary: dict[str, dict[str, Any]] = Field(description="per scalar field: count, min, max, mean, median, std")
    warnings: list[str]
    timings: dict[str, float] = Field(description="library time per stage, seconds")
    elapsed_s: float = Field(description="server time for the request until the response was encoded, seconds")


class PlotResponse(BaseModel):
    """JSON variant of POST /v1/strain/plot (``output=json`` or ``Accept: application/json``)."""

    n_particles: int
    method: str
    field: str
    configuration: str
    image_png_base64: str
    summary: dict[str, dict[str, Any]]
    n_invalid: int
    flags: dict[str, int] = Field(description="number of particles with each flag set")
    warnings: list[str]
    elapsed_s: float


class FormatInfo(BaseModel):
    name: str
    extensions: list[str]
    can_read: bool
    can_write: bool
    description: str


class FormatsResponse(BaseModel):
    formats: list[FormatInfo]


class OptionInfo(BaseModel):
    model_config = ConfigDict(extra="allow")  # whatever describe_methods() adds is passed through

    name: str
    default: Any
    type: str
    description: str
    choices: list[Any] | None = None


class MethodInfo(BaseModel):
    model_config = ConfigDict(extra="allow")

    name: str
    description: str
    options: list[OptionInfo]
    fields: list[str]
    default_fields: list[str]


class FieldInfo(BaseModel):
    model_config = ConfigDict(extra="allow")

    kind: str
    description: str
    methods: list[str]


class MethodsResponse(BaseModel):
    methods: list[MethodInfo]
    fields: dict[str, FieldInfo]
    default_fields: list[str]


class JobsInfo(BaseModel):
    running: int
    max: int
    rejected: int


class HealthResponse(BaseModel):
    status: str
    version: str
    jobs: JobsInfo
