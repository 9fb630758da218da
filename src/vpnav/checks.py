"""Checks of the config dataclasses every stage shares, each failure one VpnavError line naming the field.

``check_field_kinds`` reads the fields' annotations: a field annotated with a ``Literal`` (or an Optional of one)
holds one of its values, and a ``float`` field holds a finite number. ``first_failure`` raises the message of
the first failed (condition, message) pair of a config's range checks.
"""

from __future__ import annotations

import functools
import math
import typing
from collections.abc import Iterable
from dataclasses import fields
from types import NoneType, UnionType
from typing import Any, Literal

from vpnav.errors import VpnavError


def type_options(annotation: Any) -> tuple[Any, ...]:
    """The members of a union annotation (``int | None`` -> (int, NoneType)); any other annotation alone."""
    if typing.get_origin(annotation) in (typing.Union, UnionType):
        return typing.get_args(annotation)
    return (annotation,)


def literal_values(annotation: Any) -> tuple[Any, ...]:
    """The values the ``Literal`` members of an annotation allow (empty when it has none)."""
    return tuple(value for option in type_options(annotation) if typing.get_origin(option) is Literal
                 for value in typing.get_args(option))


@functools.cache
def _field_annotations(cls: type) -> tuple[tuple[str, Any], ...]:
    hints = typing.get_type_hints(cls)
    return tuple((f.name, hints[f.name]) for f in fields(cls))


def check_field_kinds(instance: Any, what: str) -> None:
    """Raise VpnavError ("bad WHAT: ...") when a Literal-annotated field of the dataclass ``instance`` holds
    another value, or a float field holds anything but a finite number (None where the annotation allows it)."""
    for name, annotation in _field_annotations(type(instance)):
        value = getattr(instance, name)
        options = type_options(annotation)
        if value is None and NoneType in options:
            continue
        allowed = literal_values(annotation)
        if allowed and value not in allowed:
            raise VpnavError(f"bad {what}: {name} must be one of {', '.join(map(str, allowed))}, not {value!r}")
        is_number = isinstance(value, int | float) and not isinstance(value, bool)
        if float in options and not (is_number and math.isfinite(value)):
            raise VpnavError(f"bad {what}: {name} must be a finite number, not {value!r}")


def first_failure(what: str, checks: Iterable[tuple[bool, str]]) -> None:
    """Raise VpnavError ("bad WHAT: MESSAGE") with the message of the first check whose condition is false."""
    for ok, message in checks:
        if not ok:
            raise VpnavError(f"bad {what}: {message}")
