"""Pydantic models of the HTTP edge only: the form fields of the strain requests (validated, and the
source of their OpenAPI schema) and the responses (for /docs).

The strain response itself is encoded by :mod:`service.encode` for speed; its
model here documents the shape.
"""
from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

import fem_strain
from fem_strain import CONFIGURATIONS, DEFAULT_FIELDS, RESULT_FORMATS, InputError, Snapshot
from fem_strain.result import check_element_fields
from fem_strain.methods import DEFAULT_METHOD, method_names
from fem_strain.plot import check_scale_options

#: text values that mean "not given" (a browser form sends empty fields)
NONE_VALUES = ("", "none", "null")
_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off", "")


def _blank_to_none(v):
    if v is None:
        return None
    text = str(v).strip()
    return None if text.lower() in NONE_VALUES else text


def element_choice(text):
    """The ``element_fields`` form value as the library's writers' ``element=``: ``True`` (``true``,
    ``all``...: every requested field that has element values), ``()`` (not given, ``false``, ``none``)
    or the names of a comma list, checked by the library (:func:`fem_strain.result.check_element_fields`:
    fields of ``H`` or ``area``; InputError otherwise)."""
    if text is None:
        return ()
    low = str(text).strip().lower()
    if low in _TRUE or low == "all":
        return True
    if low in _FALSE or low in NONE_VALUES:
        return ()
    return check_element_fields(str(text))


class AnalysisForm(BaseModel):
    """The text fields shared by ``POST /v1/strain`` and ``POST /v1/strain/plot`` (multipart),
    validated once the upload is complete.

    The files ``reference`` and ``current`` are not part of it (they are read by the
    library's readers); every field not named here is a method option, kept as text in
    :attr:`options` and validated by the library (``GET /v1/methods`` lists them)."""

    model_config = ConfigDict(extra="allow")

    method: str = Field(DEFAULT_METHOD, description="strain method (see GET /v1/methods)",
                        json_schema_extra={"enum": list(method_names())})
    fields: str | None = Field(None, description="comma list of fields; default " + ",".join(DEFAULT_FIELDS)
                               + " (see GET /v1/methods)")
    format: str | None = Field(None, description="input format of both files (default: from the file names)")
    reference_format: str | None = Field(None, description="input format of the reference file (default: format)")
    current_format: str | None = Field(None, description="input format of the current file (default: format)")
    reference_frame: int = Field(0, description="frame of a multi-frame reference file (-1: last)")
    current_frame: int = Field(0, description="frame of a multi-frame current file (-1: last)")
    output: Literal[("json",) + tuple(RESULT_FORMATS)] | None = Field(
        None, description="response format; default: from the Accept header, else json")
    common_only: bool = Field(False, description="analyse the particles present in both files instead of "
                              "refusing different ids")
    columns: str | None = Field(None, description="column roles of both files, e.g. x=pos_x,y=pos_y,radius=RAD "
                                "(default: the usual names and aliases, any case)")
    plane: Literal[Snapshot.PLANES] | None = Field(None, description="project 3D positions on this plane "
                                                   "(3D data are refused without it)")

    @field_validator("method", mode="before")
    @classmethod
    def _method(cls, v):
        return str(v).strip() or DEFAULT_METHOD  # an unknown name is the library's error, with the valid ones

    @field_validator("fields", mode="before")
    @classmethod
    def _fields(cls, v):
        return None if v is None or not str(v).strip() else str(v)

    @field_validator("format", "reference_format", "current_format", "columns", "plane", mode="before")
    @classmethod
    def _optional_text(cls, v):
        return _blank_to_none(v)

    @field_validator("output", mode="before")
    @classmethod
    def _output(cls, v):
        out = _blank_to_none(v)
        if out is not None and out.lower() not in cls.output_choices():
            raise ValueError(f"output must be one of {', '.join(cls.output_choices())}; got {v!r}")
        return None if out is None else out.lower()

    @field_validator("reference_frame", "current_frame", mode="before")
    @classmethod
    def _frame(cls, v):
        try:
            return int(str(v).strip())
        except ValueError:
            raise ValueError(f"must be an integer frame index (0 = first, -1 = last), got {v!r}") from None

    @field_validator("common_only", mode="before")
    @classmethod
    def _bool(cls, v):
        low = str(v).strip().lower()
        if low in _TRUE or low in _FALSE:
            return low in _TRUE
        raise ValueError(f"must be true or false, got {v!r}")

    @field_validator("columns")
    @classmethod
    def _columns(cls, v):
        if v is not None:
            try:
                fem_strain.io.parse_columns(v)
            except InputError as e:
                raise ValueError(str(e)) from None
        return v

    @classmethod
    def output_choices(cls) -> tuple[str, ...]:
        return ("json",) + tuple(RESULT_FORMATS)

    @property
    def element(self):
        """The writers' ``element=`` (per-triangle values): none here; see :attr:`StrainForm.element`."""
        return ()

    @property
    def column_roles(self) -> dict | None:
        """``columns`` as ``read_snapshot``'s ``columns=`` dict (None: the default names)."""
        return None if self.columns is None else fem_strain.io.parse_columns(self.columns)

    @property
    def options(self) -> dict[str, str | None]:
        """The method options: every other field, as text (``""``, ``none``, ``null`` -> None)."""
        return {k: _blank_to_none(v) for k, v in (self.model_extra or {}).items()}


class StrainForm(AnalysisForm):
    """The text fields of ``POST /v1/strain``: the shared ones plus the per-triangle values' choice."""

    element_fields: str | None = Field(
        None, description="per-triangle (FEM element) values in an npz/vtu/json response: true or all (those of "
        "every requested field that has them), or a comma list of fields of H, e.g. E12,J (or area); default "
        "none (the triangles are still sent; csv has no per-element data)")

    @field_validator("element_fields", mode="before")
    @classmethod
    def _element_fields(cls, v):
        v = _blank_to_none(v)
        element_choice(v)  # the library's InputError (a ValueError): this form's 422
        return v

    @property
    def element(self):
        """``element_fields`` as the writers' ``element=`` (see :func:`element_choice`)."""
        return element_choice(self.element_fields)


class PlotForm(AnalysisForm):
    """The text fields of ``POST /v1/strain/plot``: those of the strain request plus the plot's."""

    output: Literal["png", "json"] | None = Field(None, description="png, or json (the PNG in base64 and "
                                                   "summary statistics); default: from Accept, else png")
    field: str = Field("E12", description="scalar field to draw")
    configuration: Literal[CONFIGURATIONS] = Field(CONFIGURATIONS[0], description="positions the map is drawn on")
    vmin: float | None = Field(None, description="lower end of the colour scale (default: from the data's "
                               "percentiles; with vmax alone, symmetric for a signed field)")
    vmax: float | None = Field(None, description="upper end of the colour scale (default: from the data)")
    cmap: str | None = Field(None, description="matplotlib colour map, e.g. RdBu_r, viridis (default: "
                             "diverging for signed fields)")

    @field_validator("vmin", "vmax", "cmap", mode="before")
    @classmethod
    def _scale_text(cls, v):
        return _blank_to_none(v)

    @model_validator(mode="after")
    def _scale(self):
        # the library's own checks (finite numbers, vmin < vmax, a known colour map), before any upload is
        # read; its InputError is a ValueError: pydantic reports it as this form's 422
        check_scale_options(vmin=self.vmin, vmax=self.vmax, cmap=self.cmap)
        return self

    @field_validator("field", mode="before")
    @classmethod
    def _field(cls, v):
        return _blank_to_none(v) or "E12"

    @field_validator("configuration", mode="before")
    @classmethod
    def _configuration(cls, v):
        c = _blank_to_none(v) or CONFIGURATIONS[0]
        if c not in CONFIGURATIONS:
            raise ValueError(f"must be one of {', '.join(CONFIGURATIONS)}, got {v!r}")
        return c

    @classmethod
    def output_choices(cls) -> tuple[str, ...]:
        return ("png", "json")


class ErrorInfo(BaseModel):
    code: str = Field(description="stable machine-readable error code, e.g. 'unreadable_file'")
    message: str = Field(description="what went wrong and what to change, for a person")
    detail: Any = Field(None, description="structured context (upload, limit, validation errors) or null")


class ErrorResponse(BaseModel):
    """The one shape of every error response."""

    error: ErrorInfo


class ElementValues(BaseModel):
    """Per-triangle values of a JSON strain response (only with ``element_fields``)."""

    triangles: list[list[int]] = Field(description="each triangle's three vertices, as indices into ids (CCW)")
    fields: dict[str, list] = Field(description="field name -> per-triangle values, in the order of triangles "
                                    "(tensors as [T11, T12, T21, T22]; NaN as null)")
    flags: dict[str, list[bool]] = Field(description="per-triangle flags (inverted: J <= 0)")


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
    elements: ElementValues | None = Field(None, description="per-triangle (FEM element) values: present only "
                                           "when the request has element_fields")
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


class SlotsInfo(BaseModel):
    running: int
    max: int


class HealthResponse(BaseModel):
    status: str
    version: str
    jobs: JobsInfo
    #: uploads being received, and reads of an upload's first file while the rest arrives
    uploads: SlotsInfo | None = None
    read_ahead: SlotsInfo | None = None
