"""A policy's options as a frozen config dataclass: keywords in code, ``--policy-option KEY=VALUE``
strings on the command line, each parsed to its field's type with a one-line error for a bad one."""

from __future__ import annotations

import dataclasses
import math
import typing

from nbp.errors import NbpError

_WORDS = {"true": True, "yes": True, "on": True, "1": True, "false": False, "no": False, "off": False, "0": False}


def parse_flag(name: str, value) -> bool:
    """A yes/no option given in code (bool, 0/1) or as text (true/false, yes/no, on/off, 1/0)."""
    if isinstance(value, (bool, int)) and value in (0, 1):
        return bool(value)
    if isinstance(value, str) and value.strip().lower() in _WORDS:
        return _WORDS[value.strip().lower()]
    raise NbpError(f"option {name} must be true or false, got {value!r}")


def _parse(cls, name: str, value):
    hint = typing.get_type_hints(cls)[name]
    kinds = set(typing.get_args(hint) or (hint,))
    if value is None or (isinstance(value, str) and value.strip().lower() in ("none", "null") and type(None) in kinds):
        if type(None) in kinds:
            return None
        raise NbpError(f"option {name} cannot be empty")
    if bool in kinds:
        return parse_flag(name, value)
    if int in kinds and float not in kinds:
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise NbpError(f"option {name} must be an integer, got {value!r}") from None
        if not number.is_integer():
            raise NbpError(f"option {name} must be an integer, got {value!r}")
        return int(number)
    if float in kinds:
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise NbpError(f"option {name} must be a number, got {value!r}") from None
        if math.isnan(number):
            raise NbpError(f"option {name} must be a number, got {value!r}")
        return number
    if isinstance(value, bool):  # the command line's JSON made a word of a text option a bool
        return "true" if value else "false"
    return str(value)


def with_options(config, options: dict, policy: str):
    """``config`` (a frozen dataclass) with the fields named in ``options`` replaced, each value
    parsed to the field's type; an unknown name is a one-line error listing the options."""
    cls = type(config)
    fields = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(options) - set(fields))
    if unknown:
        raise NbpError(f"policy {policy!r} has no option {', '.join(unknown)} (options: {', '.join(fields)})")
    try:
        return dataclasses.replace(config, **{k: _parse(cls, k, v) for k, v in options.items()})
    except (TypeError, ValueError) as exc:
        raise NbpError(f"policy {policy!r}: bad option value ({exc})") from None
