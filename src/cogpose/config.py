"""Configuration: plain nested dicts with defaults, loadable from YAML, overridable as ``key=value``.

A config is a nested ``dict``. :func:`load_config` merges, in order: the defaults given by the caller, an
optional YAML file (which may name a ``base:`` YAML file, resolved relative to itself), and command-line
overrides such as ``model.fine.num_points=512`` or ``train.lr=1e-4`` (values parsed as YAML scalars, so
``true``, ``3``, ``1e-4``, ``[1, 2]`` work). Unknown keys in overrides are an error when ``strict``.

The training recipes of the repository's ``configs/`` folder ship inside the package as ``cogpose/configs``
(:func:`config_dir`); a config path that does not exist, such as ``configs/train_cpu_small.yaml`` outside a
checkout, is looked up there (:func:`resolve_config_path`).
"""

from __future__ import annotations

import copy
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Iterable, Mapping

from cogpose.errors import InputError


def deep_merge(base: Mapping[str, Any], update: Mapping[str, Any]) -> dict:
    """Recursively merge ``update`` into a copy of ``base`` (dicts merge, everything else replaces)."""
    out = copy.deepcopy(dict(base))
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _parse_scalar(text: str) -> Any:
    try:
        import yaml

        return yaml.safe_load(text)
    except ImportError:  # pragma: no cover - yaml is in the data extra
        import json

        try:
            return json.loads(text)
        except json.JSONDecodeError:
            return text


def apply_overrides(cfg: Mapping[str, Any], overrides: Iterable[str], strict: bool = True) -> dict:
    """Apply ``a.b.c=value`` overrides to a nested dict."""
    out = copy.deepcopy(dict(cfg))
    for item in overrides:
        if "=" not in item:
            raise InputError(f"config override '{item}' must look like key.sub=value")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        node = out
        for p in parts[:-1]:
            if p not in node or not isinstance(node[p], dict):
                if strict:
                    raise InputError(f"config override '{item}': unknown section '{p}'")
                node[p] = {}
            node = node[p]
        if strict and parts[-1] not in node:
            raise InputError(f"config override '{item}': unknown key '{key}'")
        node[parts[-1]] = _parse_scalar(raw)
    return out


def config_dir() -> Path:
    """The shipped training configs: ``cogpose/configs`` (in a checkout a symlink to the repository's ``configs/``)."""
    return Path(__file__).resolve().parent / "configs"


def resolve_config_path(path: str | Path) -> Path:
    """``path`` if it is a file, else the shipped config it names (``configs/x.yaml``, ``x.yaml`` or ``x``).

    Raises :class:`InputError` naming the shipped configs when neither exists.
    """
    path = Path(path)
    if path.is_file() or path.is_absolute():
        return path
    parts = path.parts[1:] if path.parts[:1] == ("configs",) else path.parts
    if parts:
        shipped = config_dir().joinpath(*parts)
        for cand in (shipped, shipped.with_name(shipped.name + ".yaml")):
            if cand.is_file():
                return cand
    names = sorted(str(p.relative_to(config_dir())) for p in config_dir().glob("*.yaml")) if config_dir().is_dir() else []
    raise InputError(f"config file '{path}' does not exist (shipped configs: {', '.join(names) or 'none found'})")


def load_yaml(path: str | Path) -> dict:
    """Load a YAML config file (:func:`resolve_config_path`); a top-level ``base: other.yaml`` is merged underneath."""
    import yaml

    path = resolve_config_path(path)
    if not path.is_file():
        raise InputError(f"config file '{path}' does not exist")
    with open(path) as f:
        data = yaml.safe_load(f) or {}
    if not isinstance(data, dict):
        raise InputError(f"config file '{path}' must hold a mapping at the top level")
    base = data.pop("base", None)
    if base:
        data = deep_merge(load_yaml(path.parent / base), data)
    return data


def load_config(
    defaults: Mapping[str, Any],
    path: str | Path | None = None,
    overrides: Iterable[str] = (),
    strict: bool = True,
) -> dict:
    """defaults <- YAML file <- ``key=value`` overrides."""
    cfg = copy.deepcopy(dict(defaults))
    if path is not None:
        cfg = deep_merge(cfg, load_yaml(path))
    return apply_overrides(cfg, overrides, strict=strict)


def load_recipe(cls: type, path: str | Path | None = None, overrides: Iterable[str] = (),
                nested: Mapping[str, Mapping[str, Any]] | None = None) -> Any:
    """A recipe dataclass ``cls`` from its defaults <- YAML ``path`` (None: none) <- ``key=value`` overrides; a key
    the dataclass lacks is an InputError. ``nested``: ``{key: defaults}`` of dict-valued keys, merged under the file's
    values so that ``key.sub=value`` overrides are checked against them."""
    import dataclasses

    base = {f.name: f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
            for f in dataclasses.fields(cls)}  # fmt: skip
    d = {**base, **(load_yaml(path) if path else {})}
    unknown = set(d) - set(base)
    if unknown:
        raise InputError(f"{cls.__name__} config {path}: unknown keys {sorted(unknown)}")
    for key, defaults in (nested or {}).items():
        d[key] = {**defaults, **dict(d[key] or {})}
    return cls(**apply_overrides(d, overrides))


def to_namespace(d: Mapping[str, Any]) -> SimpleNamespace:
    """Nested dict -> nested SimpleNamespace (LightGlue-style ``self.conf.x.y`` access)."""
    return SimpleNamespace(**{k: to_namespace(v) if isinstance(v, Mapping) else v for k, v in d.items()})
