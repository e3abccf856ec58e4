"""Command-line flags from a config dataclass, as CleanRL's ``Args``: one flag per field
(``batch_size`` is ``--batch-size``), its help text the docstring under the field, its allowed
values (``field(metadata={"choices": ...})``) shown as ``{a,b,c}``, ``(required)`` where the
field says ``metadata={"required": True}``, its default otherwise. Fields with
``metadata={"cli": False}`` (values a program records, not settings) get no flag. A field that
is itself a dataclass (a method's settings in :class:`clfd.config.TrainConfig`) gives a group
of flags, one per field of it, each named by its ``metadata={"flag": ...}`` (flat:
``--cmc-negatives``). A field typed ``X | None`` (default ``None``: "not given", so that
another default applies, a profile's or the simulator's) is a flag of type ``X``;
``metadata={"shown": ...}`` is the default its help shows then. ``metadata={"nargs": "+"}``
takes several space-separated values (a shell glob: ``--checkpoint runs/*/best.pt``);
``metadata={"positional": True}`` makes the field an argument without a flag (``clfd
export-lerobot DATA``); ``metadata={"nargs": "?", "const": ...}`` a flag whose value may be left
out (``--check`` or ``--check DIR``).

A flag left unset parses to ``None``, so that a config file's value (``clfd train --config``)
or the field's default applies: :func:`given`. Checking the values is the dataclass's own
``validate()`` (:func:`check_choices` for the allowed values), one place whether they come from
flags, a file or Python.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import math
import textwrap
from typing import Any

from clfd import InvalidInputError

__all__ = [
    "add_arguments",
    "check_choices",
    "check_positive",
    "choice",
    "field_docs",
    "flag_name",
    "given",
    "setting",
]


def choice(default: str, choices: Any, **metadata: Any) -> Any:
    """A field whose value is one of ``choices`` (a tuple, or a registry dict: its keys, as
    they are when the value is checked)."""
    return dataclasses.field(default=default, metadata={"choices": choices, **metadata})


def setting(default: Any, flag: str) -> Any:
    """A field of a nested settings class (a method's) with its own flag name, ``flag``
    (``--cmc-negatives`` for CMC's ``negatives``), also its key in flat config files."""
    return dataclasses.field(default=default, metadata={"flag": flag})


def field_docs(cls: type) -> dict[str, str]:
    """The docstring written under each field of the dataclass ``cls``, on one line."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):  # no source (a frozen application): flags without help
        return {}
    body = ast.parse(source).body[0].body  # type: ignore[attr-defined]
    docs = {}
    for node, after in zip(body, body[1:], strict=False):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        ):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def _default(f: dataclasses.Field) -> Any:
    return f.default_factory() if f.default is dataclasses.MISSING else f.default  # type: ignore[misc]


def flag_name(f: dataclasses.Field) -> str:
    """The field's flag name (``cmc_negatives`` for ``--cmc-negatives``): its ``flag``
    metadata, else its own name."""
    return f.metadata.get("flag", f.name)


def _flag_fields(cls: type) -> list[dataclasses.Field]:
    """The fields of ``cls`` that are flags, a nested dataclass's fields in its place."""
    fields = []
    for f in dataclasses.fields(cls):
        if not f.metadata.get("cli", True):
            continue
        if dataclasses.is_dataclass(_default(f)):
            fields += _flag_fields(type(_default(f)))
        else:
            fields.append(f)
    return fields


def add_arguments(parser: argparse.ArgumentParser | argparse._ArgumentGroup, cls: type) -> None:
    """One flag per field of the dataclass ``cls`` (see the module)."""
    docs = field_docs(cls)
    for f in dataclasses.fields(cls):
        if not f.metadata.get("cli", True):
            continue
        default = _default(f)
        if dataclasses.is_dataclass(default):
            group = parser.add_argument_group(docs.get(f.name) or f.metadata.get("doc") or f.name)
            add_arguments(group, type(default))
            continue
        flag = "--" + flag_name(f).replace("_", "-")
        text = docs.get(f.name) or f.metadata.get("doc", "")
        if f.metadata.get("positional"):
            pass
        elif f.metadata.get("required"):
            text += " (required)"
        elif "(default" not in text and "(required" not in text:
            shown = f.metadata.get("shown", default)
            shown = ("on" if shown else "off") if isinstance(shown, bool) else shown
            shown = "none" if shown == "" else shown
            text += f" (default: {shown})"
        text = text.strip().replace("%", "%%")
        choices = f.metadata.get("choices")
        metavar = "{" + ",".join(choices) + "}" if choices else None
        kind = str(f.type).removesuffix(" | None")  # None: "not given", as an unset flag
        if f.metadata.get("positional"):
            parser.add_argument(flag_name(f), metavar=flag_name(f).upper(), help=text)
        elif f.metadata.get("nargs") == "?":  # the flag alone means its const
            parser.add_argument(
                flag,
                nargs="?",
                const=f.metadata["const"],
                metavar=f.metadata.get("metavar", flag_name(f).upper()),
                help=text,
            )
        elif f.metadata.get("nargs"):  # several values, space-separated (a shell glob)
            parser.add_argument(
                flag, nargs=f.metadata["nargs"], required=f.metadata.get("required", False),
                metavar=flag_name(f).upper(), help=text,
            )  # fmt: skip
        elif kind == "bool":
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, help=text)
        elif kind == "list[str]":
            allowed = f" of {','.join(choices)}" if choices else ""
            parser.add_argument(
                flag,
                type=lambda s: [c for c in s.split(",") if c],
                metavar="A,B,...",
                help=f"comma-separated{allowed}: {text}",
            )
        else:
            convert = {"int": int, "float": float}.get(kind, str)
            parser.add_argument(flag, type=convert, metavar=metavar, help=text)


def given(args: argparse.Namespace, cls: type) -> dict[str, Any]:
    """The flags of ``cls`` set on the command line (unset flags left out), by flag name."""
    values = {flag_name(f): getattr(args, flag_name(f), None) for f in _flag_fields(cls)}
    return {k: v for k, v in values.items() if v is not None}


def check_choices(config: Any) -> None:
    """Raises InvalidInputError for a field outside its ``choices`` (named by its flag)."""
    for f in dataclasses.fields(config):
        allowed = f.metadata.get("choices")
        value = getattr(config, f.name)
        if value is None:  # not given
            continue
        values = value if isinstance(value, list | tuple) else [value]  # a list field's items
        for item in values:
            if allowed is not None and item not in allowed:
                raise InvalidInputError(
                    f"{flag_name(f)} must be one of {', '.join(allowed)}, got {item!r}"
                )


def check_positive(name: str, value: float) -> None:
    """Raises InvalidInputError unless ``value`` is a finite positive number."""
    if not (value > 0 and math.isfinite(value)):  # temperature 0 gave a NaN loss
        raise InvalidInputError(f"{name} must be a positive number, got {value}")
