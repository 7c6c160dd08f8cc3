"""Command-line flags from the typed config models: each default is written once, in the model.

``add_field_flag(parser, Model, "state_budget")`` adds ``--state-budget`` with the model's
default, its description as help and a type from its annotation; the parsed value lands under
the field's own name, so ``Model(**picked(args, fields))`` validates it and
``errors.from_validation`` names the flag in its one sentence.
"""

from __future__ import annotations

import argparse
import types
import typing
from typing import Iterable

from pydantic import BaseModel


def _on_off(text: str) -> bool:
    value = text.strip().lower()
    if value in ("on", "true", "yes", "1"):
        return True
    if value in ("off", "false", "no", "0"):
        return False
    raise argparse.ArgumentTypeError(f"must be on or off, got {text!r}")


def _scalar(annotation):
    """(type, choices) for a field's annotation: int, float, str, bool, a Literal, or X | None."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        (annotation,) = [a for a in typing.get_args(annotation) if a is not type(None)]
        origin = typing.get_origin(annotation)
    if origin is typing.Literal:
        return str, list(typing.get_args(annotation))
    if annotation is bool:
        return _on_off, None
    return annotation, None


def add_field_flag(parser, model: type[BaseModel], field: str, flag: str | None = None, **kwargs) -> None:
    """``--field-name`` for one field of ``model`` (see the module docstring)."""
    info = model.model_fields[field]
    default = info.get_default(call_default_factory=True)
    kind, choices = _scalar(info.annotation)
    kwargs.setdefault("default", default)
    kwargs.setdefault("dest", field)
    if "action" not in kwargs:
        kwargs.setdefault("type", kind)
        if choices:
            kwargs.setdefault("choices", choices)
        elif kind is _on_off:
            kwargs.setdefault("metavar", "on|off")
    text = kwargs.pop("help", None) or info.description or ""
    default = kwargs["default"]        # the flag's own (a command may take its default elsewhere: None)
    shown = {True: "on", False: "off"}.get(default, default) if isinstance(default, bool) else default
    kwargs["help"] = f"{text} (default {shown})" if default is not None and kwargs.get("action") is None \
        else text
    parser.add_argument(flag or "--" + field.replace("_", "-"), **kwargs)


def picked(args: argparse.Namespace, fields: Iterable[str]) -> dict:
    """The parsed values of ``fields`` (flags added by ``add_field_flag``)."""
    return {name: getattr(args, name) for name in fields}
