"""Typed configs: yaml files in ``configs/`` + ``key=value`` overrides -> frozen-at-use dataclasses.

Every command of the project takes ``--config FILE`` and ``key=value`` overrides with dotted keys
(``train.lr=1e-4``). Loading validates everything: an unknown key, a value of the wrong type or a
value outside its allowed set raises :class:`ConfigError` naming the key and where it came from
(the yaml file or the command line). ``save_resolved`` writes the resolved config next to the
outputs of a command so a run can be repeated exactly.

Config classes are plain ``@dataclass`` es; a field's allowed values are restricted by its type,
``typing.Literal["a", "b"]`` (strings; :func:`check_choices` checks them on a config built in
code), by ``field(metadata={"choices": (...)})`` where ``Literal`` cannot say it (numbers:
PEP 586 has no float literals) or by ``metadata={"min": 0}``. Every float (and every float in
a list or tuple) must be finite: ``nan`` and ``inf`` are refused unless the field says
``metadata={"allow_nonfinite": True}`` (none does today). Nested dataclasses are nested
mappings in yaml. Each field carries a one-line docstring (the string literal under it) that
``describe`` shows in ``--help``.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import math
import os
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

__all__ = ["ConfigError", "load_config", "apply_overrides", "to_dict", "save_resolved", "describe",
           "from_dict", "check_choices"]

T = TypeVar("T")


class ConfigError(ValueError):
    """A config value is unknown, of the wrong type or out of range. The message names the key."""


def _field_docs(cls: type) -> dict[str, str]:
    """One-line docstrings written under dataclass fields (nerfstudio style)."""
    try:
        src = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    import textwrap

    tree = ast.parse(textwrap.dedent(src))
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    docs: dict[str, str] = {}
    for a, b in zip(body, body[1:]):
        if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name) and isinstance(b, ast.Expr) \
                and isinstance(getattr(b, "value", None), ast.Constant) and isinstance(b.value.value, str):
            docs[a.target.id] = " ".join(b.value.value.split())
    return docs


def _type_name(tp: Any) -> str:
    if typing.get_origin(tp) is typing.Literal:
        return "{" + ", ".join(repr(a) for a in typing.get_args(tp)) + "}"
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, key: str, src: str) -> Any:
    """Check/convert ``value`` to type ``tp`` or raise ConfigError naming ``key`` and ``src``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key, src)
            except ConfigError:
                pass
        raise ConfigError(f"{src}: key '{key}': expected {_type_name(tp)}, got {value!r}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{src}: key '{key}': expected one of {list(args)}, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{src}: key '{key}': expected a mapping for section {tp.__name__}, "
                              f"got {value!r}")
        return from_dict(tp, value, src, prefix=key + ".")
    if origin in (list, tuple):
        if isinstance(value, str):
            value = yaml.safe_load(value) if value.strip().startswith("[") else [v for v in value.split(",") if v]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{src}: key '{key}': expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{src}: key '{key}': expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(v, a, f"{key}[{i}]", src) for i, (v, a) in enumerate(zip(value, args)))
        inner = args[0] if args else Any
        out = [_coerce(v, inner, f"{key}[{i}]", src) for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if tp is Any:
        return value
    if tp in (bool, int, float, str):
        return _coerce_scalar(value, tp, key, src)
    if tp is dict or typing.get_origin(tp) is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{src}: key '{key}': expected a mapping, got {value!r}")
        return dict(value)
    return value


def _coerce_scalar(value: Any, tp: type, key: str, src: str) -> Any:
    """:func:`_coerce` for ``tp`` bool, int, float or str (strings of numbers and bools are
    parsed; a bool is never a number)."""
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{src}: key '{key}': expected bool (true/false), got {value!r}")
    if tp is int:
        if isinstance(value, bool):
            raise ConfigError(f"{src}: key '{key}': expected int, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, str):
            try:
                return int(value)
            except ValueError:
                pass
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise ConfigError(f"{src}: key '{key}': expected int, got {value!r}")
    if tp is float:
        if isinstance(value, bool):
            raise ConfigError(f"{src}: key '{key}': expected float, got {value!r}")
        if isinstance(value, (int, float)):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
        raise ConfigError(f"{src}: key '{key}': expected float, got {value!r}")
    if tp is str:
        if isinstance(value, (str, int, float)) and not isinstance(value, bool):
            return str(value)
        raise ConfigError(f"{src}: key '{key}': expected str, got {value!r}")
    raise AssertionError(tp)  # pragma: no cover  (tp is one of the four)


def _non_finite(value: Any) -> Any:
    """The first non-finite float in ``value`` (a float or a list/tuple of them), else None."""
    if isinstance(value, float):
        return value if not math.isfinite(value) else None
    if isinstance(value, (list, tuple)):
        for v in value:
            bad = _non_finite(v)
            if bad is not None:
                return bad
    return None


def _check_meta(f: dataclasses.Field, value: Any, key: str, src: str) -> None:
    md = f.metadata or {}
    if not md.get("allow_nonfinite", False):
        bad = _non_finite(value)
        if bad is not None:
            raise ConfigError(f"{src}: key '{key}': expected a finite number, got {bad!r}")
    if "choices" in md and value not in md["choices"]:
        raise ConfigError(f"{src}: key '{key}': expected one of {list(md['choices'])}, got {value!r}")
    if value is None:
        return
    if "min" in md and value < md["min"]:
        raise ConfigError(f"{src}: key '{key}': must be >= {md['min']}, got {value!r}")
    if "max" in md and value > md["max"]:
        raise ConfigError(f"{src}: key '{key}': must be <= {md['max']}, got {value!r}")


def _choices(tp: Any) -> tuple | None:
    """The allowed values of a ``Literal[...]`` (or ``Literal[...] | None``) type; None otherwise."""
    if typing.get_origin(tp) is typing.Literal:
        return typing.get_args(tp)
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        lits = [_choices(a) for a in typing.get_args(tp) if a is not type(None)]
        if len(lits) == 1 and lits[0] is not None:
            return lits[0] + ((None,) if type(None) in typing.get_args(tp) else ())
    return None


def check_choices(cfg: Any) -> None:
    """Raise ValueError naming the key for a field of the dataclass instance ``cfg`` (not its
    nested sections) whose value is not one of its ``Literal`` type's values or its
    ``metadata["choices"]``. The config loader checks the same while it builds a config; this is
    for the ``validate()`` of a config built in code (``ExtractorConfig(per_object="tial")``)."""
    hints = typing.get_type_hints(type(cfg))
    for f in dataclasses.fields(cfg):
        allowed = _choices(hints.get(f.name)) or (f.metadata or {}).get("choices")
        value = getattr(cfg, f.name)
        if allowed is not None and value not in allowed:
            raise ValueError(f"key '{f.name}': expected one of {list(allowed)}, got {value!r}")


def from_dict(cls: type[T], data: dict, src: str = "<dict>", prefix: str = "") -> T:
    """Build dataclass ``cls`` from a nested mapping; unknown keys and bad types raise ConfigError."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [k for k in data if k not in fields]
    if unknown:
        raise ConfigError(f"{src}: unknown key '{prefix}{unknown[0]}' (known keys: "
                          f"{', '.join(prefix + k for k in fields)})")
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            v = _coerce(data[name], hints[name], prefix + name, src)
            _check_meta(f, v, prefix + name, src)
            kwargs[name] = v
    try:
        obj = cls(**kwargs)
    except TypeError as e:
        raise ConfigError(f"{src}: {e}") from e
    post = getattr(obj, "validate", None)
    if callable(post):
        try:
            post()
        except ValueError as e:
            raise ConfigError(f"{src}: {e}") from e
    return obj


def to_dict(cfg: Any) -> dict:
    """Plain nested dict of a config (tuples become lists) for yaml/json."""
    def conv(x):
        if dataclasses.is_dataclass(x):
            return {f.name: conv(getattr(x, f.name)) for f in dataclasses.fields(x)}
        if isinstance(x, (list, tuple)):
            return [conv(v) for v in x]
        if isinstance(x, Path):
            return str(x)
        return x
    return conv(cfg)


def _parse_scalar(text: str) -> Any:
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def apply_overrides(data: dict, overrides: list[str], cls: type | None = None) -> dict:
    """Merge ``key=value`` strings (dotted keys) into the nested mapping ``data`` (a copy)."""
    import copy

    out = copy.deepcopy(data)
    for ov in overrides:
        if "=" not in ov:
            raise ConfigError(f"command line: override '{ov}' is not of the form key=value")
        key, text = ov.split("=", 1)
        key = key.strip()
        if not key:
            raise ConfigError(f"command line: override '{ov}' has an empty key")
        parts = key.split(".")
        node = out
        cur_cls = cls
        for i, p in enumerate(parts[:-1]):
            if cur_cls is not None:
                fmap = {f.name: f for f in dataclasses.fields(cur_cls)}
                if p not in fmap:
                    raise ConfigError(f"command line: unknown key '{'.'.join(parts[:i + 1])}'")
                hint = typing.get_type_hints(cur_cls)[p]
                if not dataclasses.is_dataclass(hint):
                    raise ConfigError(f"command line: unknown key '{key}' "
                                      f"('{'.'.join(parts[:i + 1])}' is not a section)")
                cur_cls = hint
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"command line: key '{'.'.join(parts[:i + 1])}' is not a section")
        if cur_cls is not None and parts[-1] not in {f.name for f in dataclasses.fields(cur_cls)}:
            raise ConfigError(f"command line: unknown key '{key}'")
        node[parts[-1]] = _parse_scalar(text)
    return out


def load_config(cls: type[T], path: str | os.PathLike | None = None,
                overrides: list[str] | None = None) -> T:
    """Load ``cls`` from yaml file ``path`` (optional) and apply ``key=value`` overrides.

    Errors name the file for values from the file and 'command line' for overrides.
    """
    data: dict = {}
    src = "<defaults>"
    if path is not None:
        p = Path(path)
        src = str(p)
        if not p.is_file():
            raise ConfigError(f"config file {p} does not exist")
        try:
            loaded = yaml.safe_load(p.read_text())
        except yaml.YAMLError as e:
            raise ConfigError(f"{p}: not valid yaml: {e}") from e
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, dict):
            raise ConfigError(f"{p}: expected a mapping at the top level, got {type(loaded).__name__}")
        data = loaded
    from_dict(cls, data, src)  # validate the file alone first, so its errors name the file
    if overrides:
        merged = apply_overrides(data, overrides, cls)
        return from_dict(cls, merged, f"command line (over {src})")
    return from_dict(cls, data, src)


def save_resolved(cfg: Any, out_dir: str | os.PathLike, name: str = "config.yaml") -> Path:
    """Write the resolved config as yaml into ``out_dir`` atomically; returns the path."""
    from .fsio import atomic_write_text

    return atomic_write_text(Path(out_dir) / name, yaml.safe_dump(to_dict(cfg), sort_keys=False))


def describe(cls: type, prefix: str = "") -> str:
    """Human-readable list of keys with types, defaults and docstrings (for ``--help``)."""
    lines = []
    docs = _field_docs(cls)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            lines.append(f"  [{prefix}{f.name}]  {docs.get(f.name, '')}")
            lines.append(describe(tp, prefix + f.name + "."))
            continue
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            default = f.default_factory()  # type: ignore[misc]
        else:
            default = "(required)"
        lines.append(f"  {prefix}{f.name}: {_type_name(tp)} = {default!r}  {docs.get(f.name, '')}")
    return "\n".join(lines)


def add_config_args(parser, cls: type, default_config: str | None = None) -> None:
    """Add ``--config`` and positional ``key=value`` overrides to an argparse parser."""
    import argparse

    parser.add_argument("--config", default=default_config,
                        help=f"yaml config file (default: {default_config})")
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="config overrides with dotted keys, e.g. train.lr=1e-4")
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = (parser.epilog or "") + "\nconfig keys:\n" + describe(cls)
