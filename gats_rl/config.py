"""YAML experiment presets with Hydra-style ``key.sub=value`` overrides.

A preset is a YAML file under ``examples/configs/`` (or any path). A preset may
name a ``base:`` preset whose values it updates, so that e.g. a short CPU run is
the full-length preset plus a few changes. Overrides are ``dotted.key=value``;
values are parsed as YAML (``1e-4``, ``[1, 2]``, ``null``, ``true``). An override
of a key the config does not have is an error (a typo would otherwise be silently
ignored) unless it is prefixed with ``+``, as in Hydra.
"""

from __future__ import annotations

import copy
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml

__all__ = ["CONFIG_DIR", "available_presets", "load_config", "apply_overrides", "config_get"]


class _Loader(yaml.SafeLoader):
    """SafeLoader that reads ``1e-4`` as a float (YAML 1.1, PyYAML's default, needs ``1.0e-4``)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


def parse_yaml(text):
    return yaml.load(text, Loader=_Loader)


#: Presets shipped with the repository.
CONFIG_DIR = Path(__file__).resolve().parents[1] / "examples" / "configs"


def available_presets() -> list[str]:
    return sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


def _preset_path(preset: str | Path) -> Path:
    path = Path(preset)
    if path.suffix in (".yaml", ".yml") and path.exists():
        return path
    candidate = CONFIG_DIR / f"{preset}.yaml"
    if candidate.exists():
        return candidate
    raise ValueError(
        f"unknown preset {str(preset)!r}: not a YAML file and not one of the presets in "
        f"{CONFIG_DIR}: {available_presets()}"
    )


def _merge(base: dict, update: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _load_preset(preset: str | Path, seen: tuple = ()) -> dict:
    path = _preset_path(preset)
    if path in seen:
        raise ValueError(f"preset {path} includes itself through 'base:'")
    with open(path) as f:
        cfg = parse_yaml(f) or {}
    if not isinstance(cfg, dict):
        raise ValueError(f"preset {path} must hold a mapping, got {type(cfg).__name__}")
    base = cfg.pop("base", None)
    if base is not None:
        cfg = _merge(_load_preset(base, (*seen, path)), cfg)
    return cfg


def apply_overrides(cfg: dict, overrides: Iterable[str]) -> dict:
    """Returns a copy of ``cfg`` with ``dotted.key=value`` overrides applied."""
    cfg = copy.deepcopy(cfg)
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} must look like key.sub=value")
        key, raw = item.split("=", 1)
        add = key.startswith("+")
        parts = key.lstrip("+").split(".")
        node = cfg
        for i, part in enumerate(parts[:-1]):
            if part not in node or not isinstance(node[part], dict):
                if not add:
                    raise ValueError(
                        f"override {item!r}: no section {'.'.join(parts[: i + 1])!r}; "
                        f"sections here: {sorted(k for k, v in node.items() if isinstance(v, dict))}"
                    )
                node[part] = {}
            node = node[part]
        if parts[-1] not in node and not add:
            raise ValueError(
                f"override {item!r}: unknown key {key!r}; keys here: {sorted(node)} "
                f"(prefix with '+' to add a new key)"
            )
        node[parts[-1]] = parse_yaml(raw) if raw != "" else None
    return cfg


def load_config(preset: str | Path, overrides: Iterable[str] = ()) -> dict:
    """Loads a preset (name or path), resolves ``base:`` and applies overrides."""
    return apply_overrides(_load_preset(preset), overrides)


def config_get(cfg: dict, dotted: str, default: Any = None) -> Any:
    node: Any = cfg
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return default
        node = node[part]
    return node
