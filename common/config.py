"""Settings from flags, a TOML file and ``FMLIRL_*`` environment variables, into pydantic models.

Every field of a (nested) settings model becomes a flag ``--section.field-name`` (top-level
fields: ``--field-name``), a TOML key ``[section] field_name`` and an environment variable
``FMLIRL_SECTION__FIELD_NAME``. Precedence: defaults < TOML < environment < flags. Unknown keys
are rejected with the key named.
"""

from __future__ import annotations

import argparse
import json
import os
import tomllib
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

M = TypeVar("M", bound=BaseModel)
ENV_PREFIX = "FMLIRL_"


class ConfigError(ValueError):
    """Settings that cannot be used; the message names the source and key."""


def _is_model(tp: Any) -> bool:
    return isinstance(tp, type) and issubclass(tp, BaseModel)


def leaf_fields(model: type[BaseModel], prefix: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], Any]]:
    """Every leaf setting of ``model``: (path of field names, its FieldInfo), nested models
    walked into (``("sac", "batch_size")``)."""
    out: list[tuple[tuple[str, ...], Any]] = []
    for name, info in model.model_fields.items():
        if _is_model(info.annotation):
            out += leaf_fields(info.annotation, (*prefix, name))  # type: ignore[arg-type]
        else:
            out.append(((*prefix, name), info))
    return out


def _parse_text(text: str) -> Any:
    """A flag or env value: JSON where it parses (numbers, bools, lists), else the string;
    a comma list becomes a list (for tuple fields such as ``--sac.hidden 64,64``)."""
    try:
        return json.loads(text)
    except (ValueError, RecursionError):  # JSONDecodeError, overlong ints, deep nesting
        if "," in text:
            return [_parse_text(t) for t in text.split(",")]
        return text


HELP_ALL = "--help-all"


class _HelpAll(argparse.Action):
    """``--help-all``: the help with the flags :func:`add_flags` left out of ``--help``."""

    def __init__(self, option_strings: list[str], dest: str, hidden: list[tuple[argparse.Action, str]],
                 **kw: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, **kw)
        self.hidden = hidden

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: Any, option_string: str | None = None) -> None:
        for action, text in self.hidden:
            action.help = text
        parser.print_help()
        parser.exit()


def add_flags(parser: argparse.ArgumentParser, model: type[BaseModel],
              skip: tuple[str, ...] = (), preset_paths: frozenset[tuple[str, ...]] = frozenset(),
              advanced: tuple[str, ...] = ()) -> None:
    """Add one flag per leaf field of ``model`` (default None = not given), a section's flags
    under its own heading.

    A field in ``preset_paths`` is filled in by the run's preset when not given, so its help
    says so instead of showing the field's own default (which only ``--preset none`` keeps).
    The flags of the sections in ``advanced`` are listed by ``--help-all`` only."""
    groups: dict[str, Any] = {}
    hidden: list[tuple[argparse.Action, str]] = []
    for path, info in leaf_fields(model):
        if path[0] in skip:
            continue
        flag = "--" + ".".join(p.replace("_", "-") for p in path)
        tp = info.annotation
        origin = typing.get_origin(tp)
        choices = None
        if origin is typing.Literal:
            choices = list(typing.get_args(tp))
        default = info.default if not callable(info.default_factory) else "..."
        default_text = (f"default: the preset's; {default} with --preset none" if path in preset_paths
                        else f"default: {default}")
        help_text = f"{info.description or ''} ({default_text})"
        target: Any = parser
        if len(path) > 1:
            if path[0] not in groups:
                groups[path[0]] = parser.add_argument_group(f"{path[0]} settings")
            target = groups[path[0]]
        if tp is bool:
            action = target.add_argument(flag, dest=".".join(path), default=None,
                                         action=argparse.BooleanOptionalAction, help=help_text)
        elif choices:
            action = target.add_argument(flag, dest=".".join(path), default=None, choices=choices,
                                         help=help_text)
        else:
            action = target.add_argument(flag, dest=".".join(path), default=None,
                                         metavar=path[-1].upper(), help=help_text)
        if path[0] in advanced:
            action.help = argparse.SUPPRESS
            hidden.append((action, help_text))
    if hidden:
        parser.add_argument(HELP_ALL, action=_HelpAll, hidden=hidden, default=argparse.SUPPRESS,
                            help=f"show every flag, the {', '.join(advanced)} settings too")


def _set(tree: dict[str, Any], path: tuple[str, ...], value: Any) -> None:
    for p in path[:-1]:
        tree = tree.setdefault(p, {})
    tree[path[-1]] = value


def merge_trees(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``over`` laid on top, key by key and into nested mappings (over wins)."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge_trees(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) \
            else v
    return out


def load_settings(model: type[M], flags: argparse.Namespace | None = None,
                  toml_path: str | Path | None = None,
                  environ: Mapping[str, str] | None = None) -> M:
    """Build ``model`` from TOML, then ``FMLIRL_*`` variables, then flags."""
    tree: dict[str, Any] = {}
    if toml_path is not None:
        try:
            tree = tomllib.loads(Path(toml_path).read_bytes().decode("utf-8"))
        except (OSError, ValueError) as e:  # TOMLDecodeError and UnicodeDecodeError are ValueErrors
            raise ConfigError(f"{toml_path}: {e}") from None
        except RecursionError:
            raise ConfigError(f"{toml_path}: arrays or tables nested too deeply") from None
    leaves = {".".join(p): p for p, _ in leaf_fields(model)}
    env_tree: dict[str, Any] = {}
    env_names: dict[tuple[str, ...], str] = {}
    for key, value in (os.environ if environ is None else environ).items():
        if not key.startswith(ENV_PREFIX):
            continue
        dotted = key[len(ENV_PREFIX):].lower().replace("__", ".")
        if dotted not in leaves:
            raise ConfigError(f"environment variable {key}: unknown setting {dotted!r}")
        _set(env_tree, leaves[dotted], _parse_text(value))
        env_names[leaves[dotted]] = f"environment variable {key}"
    tree = merge_trees(tree, env_tree)
    flag_tree: dict[str, Any] = {}
    flag_names: dict[tuple[str, ...], str] = {}
    for dotted, value in vars(flags or argparse.Namespace()).items():
        if dotted in leaves and value is not None:
            _set(flag_tree, leaves[dotted], _parse_text(value) if isinstance(value, str) else value)
            flag_names[leaves[dotted]] = "flag --" + dotted.replace("_", "-")
    tree = merge_trees(tree, flag_tree)
    try:
        return model.model_validate(tree)
    except ValidationError as e:
        problems = "; ".join(f"{'.'.join(str(x) for x in err['loc'])}"
                             f"{_source(err['loc'], flag_names, env_names, toml_path)}: {err['msg']}"
                             if err["loc"] else str(err["msg"]).removeprefix("Value error, ")
                             for err in e.errors())
        raise ConfigError(f"invalid settings: {problems}") from None
    except RecursionError:
        source = f" (from {toml_path})" if toml_path else ""
        raise ConfigError(f"invalid settings{source}: values nested too deeply") from None


def _source(loc: tuple[Any, ...], flag_names: Mapping[tuple[str, ...], str],
            env_names: Mapping[tuple[str, ...], str], toml_path: str | Path | None) -> str:
    """Where the value at ``loc`` came from, for an error message (flags win over env over TOML)."""
    keys = tuple(str(x) for x in loc)
    for names in (flag_names, env_names):
        for n in range(len(keys), 0, -1):  # the leaf, for a loc inside a value (list item, union)
            if keys[:n] in names:
                return f" ({names[keys[:n]]})"
    return f" (from {toml_path})" if toml_path else ""


__all__ = ["ConfigError", "add_flags", "leaf_fields", "load_settings", "merge_trees"]
