"""Checks of the config dataclasses every stage shares, each failure one VpnavError line naming the field.

``check_field_kinds`` reads the fields' annotations: every field holds a value of its annotated kind, so a field
annotated with a ``Literal`` holds one of its values, an ``int`` field an integer, a ``float`` field a finite
number, a ``bool`` field True or False (None where the annotation allows it). ``first_failure`` raises the
message of the first failed (condition, message) pair of a config's range checks.
"""

from __future__ import annotations

import functools
import math
import numbers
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


def _fits(value: Any, option: Any) -> bool:
    """Whether ``value`` is of the kind ``option`` (one member of an annotation); kinds other than Literals and
    plain classes (``list[int]``, ...) are not checked."""
    if typing.get_origin(option) is Literal:
        return any(type(value) is type(allowed) and value == allowed for allowed in typing.get_args(option))
    if option is float:
        return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if option is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if typing.get_origin(option) is None and isinstance(option, type):
        return isinstance(value, option)
    return True


def kind_name(option: Any) -> str:
    """How messages name the kind ``option`` (one member of an annotation)."""
    if typing.get_origin(option) is Literal:
        return f"one of {', '.join(map(str, typing.get_args(option)))}"
    names = {NoneType: "None", float: "a finite number", int: "an integer", bool: "true or false", str: "a string"}
    return names.get(option, getattr(option, "__name__", str(option)))


@functools.cache
def _field_annotations(cls: type) -> tuple[tuple[str, Any], ...]:
    hints = typing.get_type_hints(cls)
    return tuple((f.name, hints[f.name]) for f in fields(cls))


def check_field_kinds(instance: object, what: str) -> None:
    """Raise VpnavError ("bad WHAT: NAME must be ..., not VALUE") when a field of the dataclass ``instance``
    holds a value of another kind than its annotation names."""
    # mypy checks a class against Hashable through its unbound __hash__ and rejects it; every class is hashable
    for name, annotation in _field_annotations(type(instance)):  # type: ignore[arg-type]
        value, options = getattr(instance, name), type_options(annotation)
        if not any(_fits(value, option) for option in options):
            raise VpnavError(f"bad {what}: {name} must be {' or '.join(map(kind_name, options))}, not {value!r}")


def first_failure(what: str, checks: Iterable[tuple[bool, str]]) -> None:
    """Raise VpnavError ("bad WHAT: MESSAGE") with the message of the first check whose condition is false."""
    for ok, message in checks:
        if not ok:
            raise VpnavError(f"bad {what}: {message}")
