"""Command-line plumbing shared by every CLI of the project (``thickgen``, ``train-geometry``).

Three jobs, no knowledge of what the commands do:

* **Sub-command dispatch** -- :func:`main` / :func:`build_parser` turn a ``{name: module}`` table
  into an argparse CLI. Each command module provides::

      HELP: str                      # one line for the command list
      EXAMPLES: str                  # shown at the end of ``--help``
      def add_arguments(parser): ... # argparse arguments
      def run(args) -> int: ...      # exit status

* **Configuration files** -- :func:`load_config_file` reads a JSON or YAML mapping.

* **Dataclass <-> argparse bridge** -- one flag per dataclass field, built from the field's type,
  default and metadata (:func:`add_dataclass_arguments`), and the inverse
  (:func:`dataclass_kwargs`). Every flag defaults to ``None`` and ``None`` values are pruned
  before the dataclass is built -- timm's ``create_model`` pattern -- so a default lives in one
  place, the dataclass, and ``--help`` shows it from there. An empty string given to an
  ``Optional`` field means an explicit ``None`` (``--val-split ''``).

  Configurations nest (one dataclass per concern) while their on-disk form stays one flat
  mapping: a field declared with ``metadata=FLAT`` (or ``opt(..., flat=True)``) is spliced into
  its parent by :func:`flatten` and rebuilt from the same keys by :func:`unflatten`; other
  nested dataclasses stay nested mappings (``aug: {rotation: 360, ...}``).

Field metadata understood here (all optional; :func:`opt` writes it): ``help``, ``choices``,
``flag`` (the option string, default ``--field-name``), ``flat``, ``runtime`` (options that may
change between a run and its continuation, see :func:`fingerprint`), ``cli`` (``False``: no flag),
``comma`` (a tuple field takes one comma-separated value, ``--fov 30,40``, instead of several),
``exclusive`` (fields naming the same group get mutually exclusive flags), ``default_text``
(shown in ``--help`` instead of the default, e.g. ``"required"`` for a field the command needs
although the dataclass has a default), ``argparse`` (extra ``add_argument`` keywords).

This module sits in ``shards/``, the lowest layer both CLIs import, so neither CLI imports the
other (docs/design.md, "Layers").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import numbers
import os
import typing
from importlib import import_module
from typing import Any, Callable, Dict, Iterator, Mapping, Optional, Sequence, Tuple

__all__ = ["build_parser", "main", "load_config_file", "opt", "FLAT", "flat_names", "flatten",
           "unflatten",
           "fingerprint", "check_field_types", "add_dataclass_arguments", "dataclass_kwargs",
           "merge_flat"]

FLAT = {"flat": True}
_EXPLICIT_NONE = object()   # "" given to an Optional field: keep None, do not prune it


# ------------------------------------------------------------------------ sub-command dispatch

def build_parser(commands: Mapping[str, str], prog: str,
                 description: str) -> argparse.ArgumentParser:
    """The top-level parser: ``-v`` plus one sub-parser per command module in ``commands``
    (a module that is not installed is left out; an import error inside one is raised)."""
    parser = argparse.ArgumentParser(
        prog=prog, description=description,
        epilog=("run 'COMMAND --help' for a command's options and examples; "
                "the README and docs/ describe the pipeline"),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more logging (-v info, -vv debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, modname in commands.items():
        try:
            mod = import_module(modname)
        except ModuleNotFoundError as exc:
            if exc.name != modname:
                raise
            continue  # command not available in this build
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP,
                           epilog="examples:\n" + mod.EXAMPLES.rstrip(),
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Optional[Sequence[str]], commands: Mapping[str, str], prog: str,
         description: str) -> int:
    """Parse ``argv``, set up logging (``-v``: info, ``-vv``: debug) and run the command."""
    parser = build_parser(commands, prog=prog, description=description)
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    return int(args._run(args) or 0)


def load_config_file(path: str) -> Dict[str, Any]:
    """Read a JSON or YAML (``.yaml``/``.yml``) mapping; ``ValueError`` naming the file."""
    if not os.path.isfile(path):
        raise ValueError(f"{path}: configuration file not found")
    with open(path, encoding="utf-8") as f:
        text = f.read()
    try:
        if path.endswith((".yaml", ".yml")):
            import yaml

            d = yaml.safe_load(text)
        else:
            d = json.loads(text)
    except Exception as exc:  # yaml and json raise different error types
        raise ValueError(f"{path}: cannot parse configuration ({exc})") from exc
    if not isinstance(d, dict):
        raise ValueError(f"{path}: configuration must be a mapping, got {type(d).__name__}")
    return d


# ---------------------------------------------------------------------------- field metadata

def opt(default: Any = dataclasses.MISSING, help: Optional[str] = None, *,
        default_factory: Any = dataclasses.MISSING, **meta: Any):
    """``dataclasses.field`` with the metadata this module reads (``help``, ``choices``,
    ``flag``, ``flat``, ``runtime``, ``cli``)."""
    if help is not None:
        meta["help"] = help
    return dataclasses.field(default=default, default_factory=default_factory, metadata=meta)


def _hints(cls) -> Dict[str, Any]:
    return typing.get_type_hints(cls)


def _strip_optional(tp) -> Tuple[Any, bool]:
    """(inner type, whether ``None`` is allowed)."""
    if typing.get_origin(tp) is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) < len(typing.get_args(tp)):
            return (args[0] if len(args) == 1 else typing.Union[tuple(args)]), True
    return tp, False


def _is_dataclass_type(tp) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


# ------------------------------------------------------------------------ flat on-disk form

def _plain(v: Any) -> Any:
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return flatten(v)
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


def _walk(cls) -> Iterator[Tuple[dataclasses.Field, Any, Tuple[str, ...]]]:
    """(field, type, path) for every leaf of ``cls`` in declaration order, ``FLAT`` fields
    expanded in place; ``path`` is the attribute path from ``cls``."""
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if f.metadata.get("flat"):
            for sub, stp, path in _walk(tp):
                yield sub, stp, (f.name,) + path
        else:
            yield f, tp, (f.name,)


def flat_names(cls) -> Tuple[str, ...]:
    """The keys of :func:`flatten`'s mapping for ``cls``, in order."""
    return tuple(f.name for f, _, _ in _walk(cls))


def flatten(obj: Any) -> Dict[str, Any]:
    """The flat mapping of a (nested) dataclass: ``FLAT`` fields spliced in place, other
    dataclasses as mappings, tuples as lists (YAML/JSON-ready)."""
    out: Dict[str, Any] = {}
    for f, _, path in _walk(type(obj)):
        v = obj
        for p in path:
            v = getattr(v, p)
        if f.name in out:
            raise TypeError(f"{type(obj).__name__}: field {f.name!r} appears twice when "
                            "flattened")
        out[f.name] = _plain(v)
    return out


def _coerce(tp, v: Any) -> Any:
    """A value read from YAML/JSON as the field's type (mappings -> dataclasses, lists ->
    tuples); scalars are left for the dataclass's own checks."""
    inner, _ = _strip_optional(tp)
    if v is None:
        return None
    if _is_dataclass_type(inner) and isinstance(v, Mapping):
        return unflatten(inner, v)
    origin = typing.get_origin(inner)
    if origin is tuple and isinstance(v, (list, tuple)):
        args = typing.get_args(inner)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], x) for x in v)
        return tuple(v)
    if origin is typing.Union and isinstance(v, list):  # e.g. Union[str, Tuple[str, ...]]
        return tuple(v)
    return v


def unflatten(cls, d: Mapping[str, Any]):
    """Rebuild ``cls`` from its :func:`flatten` form (missing keys take the defaults;
    unknown keys are a ``ValueError`` naming them)."""
    unknown = sorted(set(d) - set(flat_names(cls)))
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields: {', '.join(unknown)}")
    return _build(cls, d)


def _build(cls, d: Mapping[str, Any]):
    hints = _hints(cls)
    kw = {}
    for f in dataclasses.fields(cls):
        if f.metadata.get("flat"):
            kw[f.name] = _build(hints[f.name], d)
        elif f.name in d:
            kw[f.name] = _coerce(hints[f.name], d[f.name])
    return cls(**kw)


def fingerprint(obj: Any) -> Dict[str, Any]:
    """:func:`flatten` without the fields marked ``runtime`` (what must match for a run to be
    continued without a warning)."""
    runtime = {f.name for f, _, _ in _walk(type(obj)) if f.metadata.get("runtime")}
    return {k: v for k, v in flatten(obj).items() if k not in runtime}


def _is_int(v: Any) -> bool:
    return (not isinstance(v, bool) and isinstance(v, numbers.Real)
            and float(v).is_integer())


def _is_number(v: Any) -> bool:
    return not isinstance(v, bool) and isinstance(v, numbers.Real)


def check_field_types(obj: Any) -> None:
    """Check the scalar fields of a dataclass instance against their annotations (values
    read from YAML/JSON): ``int`` fields take integral numbers (stored as ``int``: ``256.0``
    becomes ``256``), ``float`` fields any number (kept as given), ``str`` fields strings,
    ``Mapping`` fields mappings; ``None`` passes ``Optional`` and mapping fields. Other
    annotations (nested dataclasses, tuples) are left to the dataclass. A ``ValueError``
    names the field: ``rgb_size: expected an integer, got 'x' (str)``."""
    hints = _hints(type(obj))
    for f in dataclasses.fields(obj):
        tp, optional = _strip_optional(hints[f.name])
        origin = typing.get_origin(tp) or tp
        v = getattr(obj, f.name)
        if tp is int:
            ok, want = _is_int(v), "an integer"
        elif tp is float:
            ok, want = _is_number(v), "a number"
        elif tp is str:
            ok, want = isinstance(v, str), "a string"
        elif isinstance(origin, type) and issubclass(origin, Mapping):
            ok, want, optional = isinstance(v, Mapping), "a mapping (KEY: VALUE)", True
        else:
            continue
        if v is None and optional:
            continue
        if not ok:
            raise ValueError(f"{f.name}: expected {want}, got {v!r} ({type(v).__name__})")
        if tp is int:
            object.__setattr__(obj, f.name, int(v))


def merge_flat(base: Mapping[str, Any], over: Mapping[str, Any]) -> Dict[str, Any]:
    """``base`` updated by ``over``; nested mappings (e.g. ``aug``) are merged key by key."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = merge_flat(out[k], v)
        else:
            out[k] = v
    return out


# ---------------------------------------------------------------------------- argparse bridge

def _flag(f: dataclasses.Field, prefix: str) -> str:
    return f.metadata.get("flag") or "--" + (prefix + f.name).replace("_", "-")


def _default_of(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _help(f: dataclasses.Field, optional_str: bool) -> str:
    """The field's help plus its default (``unset`` defaults are left to the help text)."""
    text, d = f.metadata.get("help", ""), _default_of(f)
    if "default_text" in f.metadata:
        tail = f"({f.metadata['default_text']})" if f.metadata["default_text"] else ""
    elif d is dataclasses.MISSING:
        tail = "(required)"
    elif d is None:
        tail = ""
    elif isinstance(d, bool):
        tail = f"(default: {'on' if d else 'off'})"
    elif isinstance(d, tuple):
        tail = f"(default: {(',' if f.metadata.get('comma') else ' ').join(str(x) for x in d)})"
    else:
        tail = f"(default: {d}" + ("; '' for none)" if optional_str else ")")
    return " ".join(t for t in (text, tail) if t).replace("%", "%%")


def _scalar(tp, optional: bool) -> Callable[[str], Any]:
    def parse(text: str):
        if optional and text == "":
            return _EXPLICIT_NONE
        return tp(text)
    parse.__name__ = getattr(tp, "__name__", "value")  # argparse's "invalid int value"
    return parse


def _comma(tp, n: Optional[int], flag: str) -> Callable[[str], Any]:
    """One comma-separated value as a tuple of ``tp`` (``n`` items, any number if None)."""
    def parse(text: str):
        try:
            v = tuple(tp(x) for x in text.split(","))
        except ValueError:
            v = None
        if v is None or (n is not None and len(v) != n):
            want = ",".join(("LO", "HI") if n == 2 else ("X",) * (n or 2)) + ("" if n else ",...")
            raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}")
        return v
    parse.__name__ = flag
    return parse


def _add_field(group, f: dataclasses.Field, tp, prefix: str) -> None:
    inner, optional = _strip_optional(tp)
    flag = _flag(f, prefix)
    kw: Dict[str, Any] = {"default": None, "dest": prefix + f.name,
                          "help": _help(f, optional and inner is str)}
    if f.metadata.get("choices"):
        kw["choices"] = tuple(f.metadata["choices"])
    if inner is not bool and "choices" not in kw:
        kw["metavar"] = flag.lstrip("-").upper().replace("-", "_")
    if inner is bool:
        kw["action"] = argparse.BooleanOptionalAction
    elif typing.get_origin(inner) is tuple:
        args = typing.get_args(inner)
        n = None if len(args) == 2 and args[1] is Ellipsis else len(args)
        if f.metadata.get("comma"):
            kw["type"] = _comma(args[0], n, flag)
            kw["metavar"] = {2: "LO,HI", 3: "X,Y,Z"}.get(n, "A,B,...")
        else:
            kw["nargs"] = "+" if n is None else n
            kw["type"] = _scalar(args[0], False)
            if n == 2:
                kw["metavar"] = ("LO", "HI")
    elif inner in (int, float, str):
        kw["type"] = _scalar(inner, optional)
    else:
        raise TypeError(f"field {f.name!r}: no command-line form for {tp!r}: give it "
                        "metadata cli=False and add the flag by hand")
    kw.update(f.metadata.get("argparse", {}))
    group.add_argument(flag, **kw)


def _cli_fields(cls, prefix: str, skip: Sequence[str]):
    """(field, type, sub_prefix) of the fields of ``cls`` that get flags; ``sub_prefix`` is
    the flag prefix of a nested dataclass (``None`` for a plain field)."""
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip or f.metadata.get("cli") is False:
            continue
        tp, _ = _strip_optional(hints[f.name])
        if _is_dataclass_type(tp):
            yield f, tp, (prefix if f.metadata.get("flat") else f"{prefix}{f.name}_")
        else:
            yield f, hints[f.name], None


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls, *, prefix: str = "",
                            skip: Sequence[str] = (), titles: Optional[Mapping[str, str]] = None,
                            title: Optional[str] = None):
    """One ``--flag`` per field of ``cls`` (every default ``None``; see the module docstring).

    The plain fields of ``cls`` go to the parser's options, or to a group titled ``title``.
    A ``FLAT`` sub-config named in ``titles`` gets a group titled ``titles[name]`` (otherwise
    its flags join its parent's), with unprefixed flags; other nested dataclasses get a group
    titled ``titles[name]`` (default: the field name) with flags prefixed by ``--{field}-``
    (``--aug-rotation``) unless a field sets its ``flag``. Booleans get ``--x/--no-x``;
    ``Tuple[float, float]`` takes two values (one ``LO,HI`` with ``comma``). Fields in
    ``skip`` or with ``cli=False`` get no flag. Returns the group of the plain fields (the
    parser without ``title``), for the flags a command adds by hand beside them.
    """
    where = parser.add_argument_group(title) if title else parser
    _add_fields(parser, where, cls, prefix, skip, titles or {}, {})
    return where


def _add_fields(parser, where, cls, prefix: str, skip: Sequence[str],
                titles: Mapping[str, str], exclusive: Dict[str, Any]) -> None:
    for f, tp, sub_prefix in _cli_fields(cls, prefix, skip):
        if sub_prefix is None:
            name = f.metadata.get("exclusive")
            if name and name not in exclusive:
                exclusive[name] = where.add_mutually_exclusive_group()
            _add_field(exclusive[name] if name else where, f, tp, prefix)
        elif f.metadata.get("flat") and f.name not in titles:
            _add_fields(parser, where, tp, sub_prefix, skip, titles, exclusive)
        else:   # groups do not nest in argparse: each one hangs off the parser
            group = parser.add_argument_group(titles.get(f.name, f.name))
            _add_fields(parser, group, tp, sub_prefix, skip, titles, exclusive)


def dataclass_kwargs(args: argparse.Namespace, cls, *, prefix: str = "",
                     skip: Sequence[str] = ()) -> Dict[str, Any]:
    """The flags given on the command line as a flat mapping (the :func:`flatten` form; nested
    non-``FLAT`` dataclasses as sub-mappings holding only their given flags). Flags left out
    (``None``) are pruned; ``''`` for an ``Optional`` field becomes ``None``."""
    out: Dict[str, Any] = {}
    for f, tp, sub_prefix in _cli_fields(cls, prefix, skip):
        if sub_prefix is not None:
            sub = dataclass_kwargs(args, tp, prefix=sub_prefix, skip=skip)
            if f.metadata.get("flat"):
                out.update(sub)
            elif sub:
                out[f.name] = sub
            continue
        v = getattr(args, prefix + f.name, None)
        if v is None:
            continue
        out[f.name] = None if v is _EXPLICIT_NONE else (tuple(v) if isinstance(v, list) else v)
    return out
