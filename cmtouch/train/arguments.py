"""Command-line flags generated from a config dataclass: one declaration per config.

Each field becomes ``--field-name`` with the field's type, its default and its help text (the field's
``metadata['help']``, else its entry in the class docstring's ``Attributes:`` section), so a front end
adds no second default that could drift from the config. A :class:`Flag` changes only how a field is
spelled or shown (old flag names, a required flag, choices, the group it belongs to), never its default.

Types: ``int``, ``float``, ``str``; ``X | None`` (the flag takes an ``X``); ``bool`` (``--name`` when
the default is False, ``--no-name`` when it is True); ``tuple[X, ...]`` (one or more values, space or
comma separated).
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import re
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Flag:
    """How one field appears on the command line where it differs from the generated ``--field-name``.

    Attributes:
      names: option strings (the first is shown in usage); empty: ``--field-name``.
      required: the flag must be given (the command line then has no default, not another one).
      help: help text instead of the field's own.
      choices: the values the flag accepts (default: the field's ``metadata['choices']``, if any).
      group: the argparse container to add the flag to (a mutually exclusive group, say); None: the parser.
    """

    names: tuple[str, ...] = ()
    required: bool = False
    help: str | None = None
    choices: tuple[Any, ...] | None = None
    group: Any = None


def field_helps(cls: type) -> dict[str, str]:
    """Each field's help text: its ``metadata['help']``, else its entry in the docstring's ``Attributes:``."""
    documented = _docstring_attributes(cls)
    return {f.name: f.metadata.get("help") or documented.get(f.name, "").removesuffix(".")
            for f in dataclasses.fields(cls)}


def add_config_arguments(parser: argparse.ArgumentParser, cls: type, flags: Mapping[str, Flag] | None = None,
                         skip: Sequence[str] = ()) -> None:
    """Adds one flag per field of the dataclass ``cls`` (except ``skip``); each flag's dest is the field's name.

    Raises:
      TypeError: a field's type is not one of those in the module doc.
    """
    flags = flags or {}
    hints = typing.get_type_hints(cls)
    helps = field_helps(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        flag = flags.get(f.name, Flag())
        default = f.default if f.default is not dataclasses.MISSING else None
        if flag.choices is None and "choices" in f.metadata:
            flag = dataclasses.replace(flag, choices=tuple(f.metadata["choices"]))
        names, kwargs = _argument(f.name, hints[f.name], default, flag)
        text = flag.help if flag.help is not None else helps[f.name]
        if kwargs.get("action") == "store_false":
            text = f"turn off: {text} (on by default)"
        elif not flag.required and kwargs.get("action") != "store_true":
            text = f"{text} (default: {_shown(default)})"
        container = flag.group if flag.group is not None else parser
        container.add_argument(*names, dest=f.name, help=text.replace("%", "%%"), **kwargs)


def config_values(cls: type, args: argparse.Namespace) -> dict[str, Any]:
    """The parsed values of ``cls``'s fields in ``args`` (fields without a flag are left to their defaults)."""
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if hasattr(args, f.name)}


def _argument(name: str, tp: Any, default: Any, flag: Flag) -> tuple[tuple[str, ...], dict[str, Any]]:
    """The option strings and ``add_argument`` keywords of one field."""
    base, many = _unwrap(name, tp)
    dashed = name.replace("_", "-")
    if base is bool and not many:
        names = flag.names or ((f"--no-{dashed}",) if default else (f"--{dashed}",))
        return names, {"action": "store_false" if default else "store_true", "default": default}
    names = flag.names or (f"--{dashed}",)
    kwargs: dict[str, Any] = {"required": True} if flag.required else {"default": default}
    if many:
        kwargs.update(nargs="+", type=_items(base), action=_Concatenate, metavar=base.__name__.upper())
    else:
        kwargs["type"] = base
    if flag.choices is not None:
        kwargs["choices"] = flag.choices
    return names, kwargs


def _unwrap(name: str, tp: Any) -> tuple[Callable[[str], Any], bool]:
    """(element type, whether the field is a tuple of them) of ``X``, ``X | None`` or ``tuple[X, ...]``."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) != 1:
            raise TypeError(f"{name}: cannot make a flag of {tp}")
        tp = args[0]
    many = typing.get_origin(tp) is tuple
    if many:
        items = typing.get_args(tp)
        if len(items) != 2 or items[1] is not Ellipsis:
            raise TypeError(f"{name}: cannot make a flag of {tp} (tuple[X, ...] only)")
        tp = items[0]
    if tp not in (int, float, str, bool):
        raise TypeError(f"{name}: cannot make a flag of {tp}")
    return tp, many


def _items(kind: Callable[[str], Any]) -> Callable[[str], tuple[Any, ...]]:
    """A converter of one command-line word, ``"0,1"`` or ``"0"``, to a tuple of ``kind``."""
    what = "an integer" if kind is int else "a number" if kind is float else "a value"

    def convert(word: str) -> tuple[Any, ...]:
        out = []
        for part in word.split(","):
            if part.strip():
                try:
                    out.append(kind(part.strip()))
                except ValueError:
                    raise argparse.ArgumentTypeError(f"{part!r} is not {what}") from None  # argparse names the flag
        return tuple(out)

    return convert


class _Concatenate(argparse.Action):
    """Joins the tuples of the words of one flag (``--classes 0,1 2`` → ``(0, 1, 2)``)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        setattr(namespace, self.dest, tuple(v for word in values for v in word))


def _shown(default: Any) -> str:
    if isinstance(default, tuple):
        return " ".join(str(v) for v in default) if default else "none"
    return str(default)


def _docstring_attributes(cls: type) -> dict[str, str]:
    """``name: text`` entries of the ``Attributes:`` section of ``cls``'s docstring (continuation lines joined)."""
    out: dict[str, str] = {}
    current, inside = None, False
    for line in (inspect.getdoc(cls) or "").splitlines():
        if line.strip() == "Attributes:":
            inside = True
            continue
        if not inside or not line.strip():
            continue
        if not line.startswith(" "):  # the next section
            break
        m = re.fullmatch(r"  (\w+): (.*)", line)
        if m:
            current = m.group(1)
            out[current] = m.group(2).strip()
        elif current is not None:
            out[current] += " " + line.strip()
    return out
