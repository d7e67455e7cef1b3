"""The device forms of the history browser: create a device, edit its name and profile.

The profile form has one input per :class:`~app.numerics.params.FitParams` field, made
from the dataclass itself (a choice for each ``Literal``, yes/no for booleans, a number
otherwise), so a new profile field appears here without a template change. An empty
input leaves the field out of the profile (the preset or the default applies). What the
form cannot check (ranges, combinations) is checked by the API's own rules
(:func:`app.devices.service.resolve_params`), whose errors name the field.
"""

from __future__ import annotations

import dataclasses
import math
import types
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

from pydantic import ValidationError

from app.core.errors import AppError
from app.devices import service as devices
from app.numerics.params import PRESETS, FitParams

#: Short help per profile field (its unit or meaning); the name is the label.
HELP = {
    "method": "auto chooses by cross-validation",
    "degree": "polynomial degree, 1–7",
    "residual_step": "residual table every k plate steps",
    "max_s_r_um": "acceptance threshold, µm",
    "max_r_max_um": "acceptance threshold, µm",
    "max_uncertainty_um": "acceptance threshold, µm",
    "stability_p": "level of the stability test, in (0, 0.5)",
    "max_outlier_fraction": "in [0, 0.5]",
    "max_age_days": "recalibration due after this many days",
    "radial_terms": "lens model, 1–4",
    "perspective": "lens model: the plate tilted against the sensor (a homography)",
    "auto_activate": "activate an accepted calibration on upload",
}
DEVICE_FIELDS = ("id", "name", "description", "unit")


@dataclass(frozen=True)
class ProfileField:
    """One input of the profile form."""

    name: str
    kind: Literal["choice", "bool", "int", "float"]
    choices: tuple[str, ...] = ()
    optional: bool = False
    default: Any = None
    help: str = ""
    #: The presets that set this field, with their values ("scanner 5, realtime 3").
    presets: str = ""


def _preset_values(name: str) -> str:
    return ", ".join(
        f"{preset} {_shown(fields[name])}"
        for preset, fields in sorted(PRESETS.items())
        if name in fields
    )


def _shown(value: Any) -> str:
    return ("yes" if value else "no") if isinstance(value, bool) else str(value)


def _field(name: str, hint: Any, default: Any) -> ProfileField:
    optional = False
    if get_origin(hint) in (Union, types.UnionType):
        args = [a for a in get_args(hint) if a is not type(None)]
        optional, hint = True, args[0]
    help_text, presets = HELP.get(name, ""), _preset_values(name)
    if get_origin(hint) is Literal:
        choices = tuple(get_args(hint))
        return ProfileField(name, "choice", choices, optional, default, help_text, presets)
    if hint is bool:
        return ProfileField(name, "bool", ("yes", "no"), optional, default, help_text, presets)
    kind: Literal["int", "float"] = "int" if hint is int else "float"
    return ProfileField(name, kind, (), optional, default, help_text, presets)


def profile_fields() -> list[ProfileField]:
    """Every profile field in the dataclass's order, with its kind and default."""
    hints = get_type_hints(FitParams)
    return [_field(f.name, hints[f.name], f.default) for f in dataclasses.fields(FitParams)]


PROFILE_FIELDS = profile_fields()
PRESET_NAMES = tuple(sorted(PRESETS))


def profile_inputs(profile: Mapping[str, Any]) -> dict[str, str]:
    """A stored profile as the form's input values."""
    out = {"preset": str(profile.get("preset") or "")}
    for f in PROFILE_FIELDS:
        value = profile.get(f.name)
        if value is None:
            out[f.name] = ""
        elif f.kind == "bool":
            out[f.name] = "yes" if value else "no"
        else:
            out[f.name] = str(value)
    return out


def _number(f: ProfileField, text: str) -> int | float:
    try:
        value: int | float = int(text) if f.kind == "int" else float(text)
    except ValueError:
        what = "an integer" if f.kind == "int" else "a number"
        raise ValueError(f"{f.name} must be {what}, got {text!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"{f.name} must be a finite number, got {text!r}")
    return value


def parse_profile(form: Mapping[str, str]) -> tuple[dict[str, Any], dict[str, str]]:
    """The profile the form describes, and its errors by field name."""
    profile: dict[str, Any] = {}
    errors: dict[str, str] = {}
    preset = form.get("preset", "").strip()
    if preset:
        if preset in PRESETS:
            profile["preset"] = preset
        else:
            errors["preset"] = f"preset must be one of {', '.join(PRESET_NAMES)}, got {preset!r}"
    for f in PROFILE_FIELDS:
        text = form.get(f.name, "").strip()
        if not text:
            continue
        if f.kind == "bool":
            if text not in ("yes", "no"):
                errors[f.name] = f"{f.name} must be yes or no, got {text!r}"
            profile[f.name] = text == "yes"
        elif f.kind == "choice":
            if text not in f.choices:
                errors[f.name] = f"{f.name} must be one of {', '.join(f.choices)}, got {text!r}"
            profile[f.name] = text
        else:
            try:
                profile[f.name] = _number(f, text)
            except ValueError as exc:
                errors[f.name] = str(exc)
    return profile, errors


def profile_errors(profile: Mapping[str, Any]) -> dict[str, str]:
    """The API's own rules on a profile (ranges, combinations), as form errors; checked
    beside the other fields' so that the form names every problem at once."""
    try:
        devices.resolve_params(profile, field="profile")
    except AppError as exc:
        return app_error_fields(exc, "profile")
    return {}


def form_field(field: str) -> str:
    """The form's input for an API error's field (``profile.degree`` → ``degree``)."""
    return field.removeprefix("body.").removeprefix("profile.") or "profile"


def app_error_fields(exc: AppError, default: str) -> dict[str, str]:
    """An API error as form errors: each named field, else ``default``."""
    named = {form_field(str(e.get("field", ""))): exc.detail for e in exc.errors or []}
    return named or {default: exc.detail}


def validation_error_fields(exc: ValidationError) -> dict[str, str]:
    """Pydantic's errors as form errors (``name must …``), by field name."""
    out: dict[str, str] = {}
    for error in exc.errors():
        name = form_field(".".join(str(p) for p in error.get("loc", ())))
        out.setdefault(name, f"{name}: {error.get('msg', 'invalid')}")
    return out
