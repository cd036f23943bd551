"""Configuration tables (TOML) checked by pydantic: what the daemon's and the hardware's configurations share.

A setting class is a pydantic dataclass with :data:`STRICT`: its fields' types and constraints are the
checks, written once, and hold wherever the values come from (a file, a command-line override, code).
:func:`construct` builds one and words pydantic's errors per key (``tracker.port: input should be less
than or equal to 65535, got 70000``); :func:`refuse_unknown` names unknown keys with the known ones.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Any, TypeVar

import pydantic
from pydantic import ConfigDict, TypeAdapter

T = TypeVar("T")

#: Strict types (an int is taken for a float, nothing else is converted: no strings for numbers, no
#: numbers for booleans), finite floats only, no unknown fields.
STRICT = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False)


def worded(error: pydantic.ValidationError, name: Callable[[str], str]) -> ValueError:
    """pydantic's errors as one ``ValueError``; ``name(key)`` says where each key is (``name("")``: the
    table, for a check of several keys)."""
    parts = []
    for e in error.errors():
        key = ".".join(str(p) for p in e["loc"])
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "value_error":
            parts.append(f"{name(key)}: {msg}")
        elif e["type"] == "missing":
            parts.append(f"{name(key)}: needed")
        else:
            parts.append(f"{name(key)}: {msg[:1].lower()}{msg[1:]}, got {e.get('input')!r}")
    return ValueError("; ".join(parts))


def construct(cls: Callable[..., T], values: Mapping[str, Any], name: Callable[[str], str]) -> T:
    """``cls(**values)``, its validation errors worded per key (:func:`worded`)."""
    try:
        return cls(**values)
    except pydantic.ValidationError as e:
        raise worded(e, name) from None


def validated(kind: Any, value: Any, name: str) -> Any:
    """``value`` checked strictly as type ``kind`` (a single key's value; ``name`` names it)."""
    try:
        return TypeAdapter(kind, config=STRICT).validate_python(value)
    except pydantic.ValidationError as e:
        raise worded(e, lambda _: name) from None


def refuse_unknown(table: Mapping[str, Any], known: Iterable[str], where: str) -> None:
    """Raise ``ValueError("{where}: a, b; known: ...")`` when ``table`` has keys that are not ``known``."""
    known = sorted(known)
    unknown = sorted(set(table) - set(known))
    if unknown:
        raise ValueError(f"{where}: {', '.join(unknown)}; known: {', '.join(known)}")
