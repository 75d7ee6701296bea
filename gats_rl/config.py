"""YAML experiment presets with Hydra-style composition and ``key.sub=value`` overrides.

A preset is a YAML file in ``gats_rl/configs/`` (package data, so any install has
them) or any path. One schema holds across the DQN, GATS, GDM and Goldfish-study
presets: ``seed``, ``device``, ``env``, ``network``, ``collector``, ``exploration``,
``buffer``, ``loss``, ``optim``, ``updates``, ``eval``, ``logger``, ``checkpoint``, and
per job ``planner``, ``dyna``, ``world_model``, ``q_prime``, ``optimism``, ``train``,
``guard``, ``study``.

A preset builds on others through a Hydra-style ``defaults:`` list, merged in order
before the preset's own values:

* ``- dqn_pong``: another preset, merged at the top level;
* ``- world_model: pong``: the fragment ``configs/world_model/pong.yaml``, merged under
  the ``world_model`` key (Hydra's config groups), so that ``gdm_pong`` and
  ``gats_pong`` share one world-model definition.

A group fragment may itself start from another option of its group (``defaults: [pong]``
in ``configs/world_model/pong_paper.yaml``). The command line picks another option of a
group the preset's ``defaults:`` name with ``group=option`` (Hydra's syntax), as in
``gats-rl gdm train ... world_model=pong_paper``.

(``base: NAME``, the older form, still reads as ``defaults: [NAME]``.) Overrides are
``dotted.key=value``; values are parsed as YAML (``1e-4``, ``[1, 2]``, ``null``,
``true``). An override of a key the config does not have is an error (a typo would
otherwise be silently ignored) unless it is prefixed with ``+``, as in Hydra.
"""

from __future__ import annotations

import copy
import difflib
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml

__all__ = ["CONFIG_DIR", "available_presets", "load_config", "apply_overrides", "migrate_config", "is_group_choice",
           "check_keys"]


#: Bounds on a YAML document (a preset, a config.yaml, an override's value). Presets nest
#: 5 levels and hold a few hundred nodes: an alias bomb or thousands of nested brackets
#: fail at once with a message, not after minutes in a MemoryError or a RecursionError.
MAX_YAML_DEPTH = 32
MAX_YAML_NODES = 100_000


class _Loader(yaml.SafeLoader):
    """SafeLoader that reads ``1e-4`` as a float (YAML 1.1, PyYAML's default, needs
    ``1.0e-4``), refuses a key given twice in one mapping (YAML would keep the last one
    silently), and bounds a document's nesting (:data:`MAX_YAML_DEPTH`) and its size with
    its aliases expanded (:data:`MAX_YAML_NODES`)."""

    _depth = 0

    def compose_node(self, parent, index):
        self._depth += 1
        try:
            if self._depth > MAX_YAML_DEPTH:
                raise yaml.composer.ComposerError(None, None, f"nested deeper than {MAX_YAML_DEPTH} levels",
                                                  self.peek_event().start_mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def compose_document(self):
        node = super().compose_document()
        if node is not None and _expanded_size(node, {}) > MAX_YAML_NODES:
            raise yaml.composer.ComposerError(None, None, f"holds more than {MAX_YAML_NODES:,} values with its "
                                              "aliases expanded (an alias bomb?)", node.start_mark)
        return node

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            first = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge" or not isinstance(key_node, yaml.ScalarNode):
                    continue
                if key_node.value in first:
                    raise yaml.constructor.ConstructorError(
                        "while reading a mapping", node.start_mark,
                        f"the key {key_node.value!r} is given twice (first on line {first[key_node.value]})",
                        key_node.start_mark)
                first[key_node.value] = key_node.start_mark.line + 1
        return super().construct_mapping(node, deep)


def _expanded_size(node, memo: dict) -> float:
    """Values in ``node`` with every alias expanded (aliases share the anchored node, so
    the count is memoised per node; a recursive alias counts as infinite)."""
    key = id(node)
    if key in memo:
        return memo[key]
    memo[key] = float("inf")  # while counting: a recursive alias reaches itself
    if isinstance(node, yaml.MappingNode):
        size = 1 + sum(_expanded_size(k, memo) + _expanded_size(v, memo) for k, v in node.value)
    elif isinstance(node, yaml.SequenceNode):
        size = 1 + sum(_expanded_size(v, memo) for v in node.value)
    else:
        size = 1
    memo[key] = size
    return size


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


#: Presets shipped with the package.
CONFIG_DIR = Path(__file__).resolve().parent / "configs"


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


def _read_yaml(path: Path) -> dict:
    try:
        with open(path) as f:
            cfg = parse_yaml(f) or {}
    except yaml.YAMLError as err:
        raise ValueError(f"preset {path} is not valid YAML: {' '.join(str(err).split())}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"preset {path} cannot be read: {err}") from None
    if not isinstance(cfg, dict):
        raise ValueError(f"preset {path} must hold a mapping, got {type(cfg).__name__}")
    return cfg


def _group_path(group: str, option: str) -> Path:
    path = CONFIG_DIR / group / f"{option}.yaml"
    if not path.exists():
        options = sorted(p.stem for p in (CONFIG_DIR / group).glob("*.yaml"))
        raise ValueError(f"unknown {group} config {option!r} in 'defaults:'; the {group} configs are {options} "
                         f"(in {CONFIG_DIR / group})")
    return path


def _group_options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONFIG_DIR / group).glob("*.yaml"))


def is_group_choice(item: str) -> bool:
    """``group=option`` with ``group`` a folder of :data:`CONFIG_DIR` (not a dotted key)."""
    key = item.split("=", 1)[0]
    return "=" in item and key.isidentifier() and (CONFIG_DIR / key).is_dir()


def _load_group(group: str, option: str, seen: tuple = ()) -> dict:
    """The fragment ``configs/<group>/<option>.yaml``, after the options of the same group
    that its own ``defaults:`` list names."""
    if option in seen:
        raise ValueError(f"{group} config {option!r} includes itself through 'defaults:'")
    part = _read_yaml(_group_path(group, option))
    defaults = part.pop("defaults", None) or []
    if not isinstance(defaults, list) or not all(isinstance(d, str) for d in defaults):
        raise ValueError(f"{group} config {option!r}: 'defaults' must list other {group} configs, got {defaults!r}")
    merged: dict = {}
    for entry in defaults:
        merged = _merge(merged, _load_group(group, entry, (*seen, option)))
    check_keys({group: part}, {group: merged}, f"{group} config {_group_path(group, option)}")
    return _merge(merged, part)


def _load_preset(preset: str | Path, seen: tuple = (), choices: dict | None = None, extra_keys=()) -> dict:
    path = _preset_path(preset)
    if path in seen:
        raise ValueError(f"preset {path} includes itself through 'defaults:'")
    cfg = _read_yaml(path)
    defaults = cfg.pop("defaults", None)
    base = cfg.pop("base", None)
    if base is not None:  # the older form of a one-entry defaults list
        defaults = [base, *(defaults or [])]
    if defaults is None:
        check_keys(migrate_config(cfg), {}, f"preset {path}", extra_keys)
        return cfg
    choices = choices if choices is not None else {}
    if not isinstance(defaults, list):
        raise ValueError(f"preset {path}: 'defaults' must be a list, got {defaults!r}")
    merged: dict = {}
    for entry in defaults:
        if isinstance(entry, str):
            merged = _merge(merged, _load_preset(entry, (*seen, path), choices))
        elif isinstance(entry, dict) and len(entry) == 1:
            (group, option), = entry.items()
            group = str(group)
            if group in choices:  # `group=option` on the command line
                option = choices[group]["option"]
                choices[group]["used"] = True
            merged = _merge(merged, {group: _load_group(group, str(option))})
        else:
            raise ValueError(f"preset {path}: a 'defaults' entry is a preset name or 'group: option', got {entry!r}")
    check_keys(migrate_config(cfg), merged, f"preset {path}", extra_keys)
    return _merge(merged, cfg)


def _dotted(cfg: dict, prefix: str = ""):
    for k, v in cfg.items():
        yield f"{prefix}{k}"
        if isinstance(v, dict):
            yield from _dotted(v, f"{prefix}{k}.")


def check_keys(own: dict, base: dict, where: str, extra_keys=()) -> None:
    """Raises a ``ValueError`` for the first key of a preset file (``own``) that neither the
    presets it builds on (``base``, its ``defaults:``) nor the schema know, naming the
    nearest known key: a typo (``optim.lrr``) would otherwise be ignored, as an override's
    would without this check. ``extra_keys``: top-level keys the caller reads itself (an
    example's ``out_dir``)."""
    from gats_rl.schema import SCHEMA

    prefixes = {".".join(k.split(".")[:i]) for k in SCHEMA for i in range(1, k.count(".") + 1)}

    def walk(node, base_node, prefix):
        for k, v in node.items():
            key = f"{prefix}{k}"
            in_base = isinstance(base_node, dict) and k in base_node
            if key in SCHEMA or (not prefix and k in extra_keys):
                continue
            if isinstance(v, dict) and (in_base or key in prefixes):
                walk(v, base_node.get(k) if in_base else None, key + ".")
            elif not in_base:
                known = sorted(set(SCHEMA) | prefixes | set(_dotted(base)))
                near = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
                hint = f" (did you mean {near[0]!r}?)" if near else ""
                raise ValueError(f"{where}: unknown key {key!r}{hint}. A preset sets keys that its defaults or the "
                                 f"schema (gats_rl/schema.py) know.")

    walk(own, base, "")


def apply_overrides(cfg: dict, overrides: Iterable[str]) -> dict:
    """Returns a copy of ``cfg`` with ``dotted.key=value`` overrides applied."""
    from gats_rl.schema import SCHEMA

    cfg = copy.deepcopy(cfg)
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} must look like key.sub=value")
        key, raw = item.split("=", 1)
        # (a key the schema knows may be set where the preset leaves it to its default)
        add = key.startswith("+") or key.lstrip("+") in SCHEMA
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
        try:
            node[parts[-1]] = parse_yaml(raw) if raw != "" else None
        except yaml.YAMLError as err:
            raise ValueError(f"override {item!r}: the value {raw!r} is not valid YAML "
                             f"({' '.join(str(err).split())[:120]})") from None
    return cfg


def load_config(preset: str | Path, overrides: Iterable[str] = (), *, extra_keys: Iterable[str] = ()) -> dict:
    """Loads a preset (name or path), resolves ``defaults:``, brings a config of an older
    schema up to date (:func:`migrate_config`), applies overrides and checks the result
    against the schema (:func:`gats_rl.schema.validate_config`)."""
    from gats_rl.schema import validate_config

    overrides = list(overrides)
    choices = {}
    for item in filter(is_group_choice, overrides):
        group, option = item.split("=", 1)
        if option not in _group_options(group):
            raise ValueError(f"override {item!r}: unknown {group} config {option!r}; the {group} configs are "
                             f"{_group_options(group)}")
        choices[group] = {"option": option, "used": False}
    cfg = _load_preset(preset, choices=choices, extra_keys=tuple(extra_keys))
    unused = [g for g, c in choices.items() if not c["used"]]
    if unused:
        raise ValueError(f"override {unused[0]}={choices[unused[0]]['option']!r}: preset {str(preset)!r} does not "
                         f"take its {unused[0]!r} section from configs/{unused[0]}/ (no '{unused[0]}: ...' in its "
                         f"'defaults:'); set single keys instead, e.g. {unused[0]}.batch_size=32")
    rest = [o for o in overrides if not is_group_choice(o)]
    return validate_config(apply_overrides(migrate_config(cfg), rest))


#: Keys renamed when the presets moved to one schema: (old dotted key, new dotted key),
#: applied in order. A run folder or checkpoint written before then still loads.
_RENAMED = {
    "gdm": [("gdm", "world_model")],  # GATS loop
    "train": [  # `gats-rl gdm train`
        ("model", "world_model.model"), ("loss", "world_model.loss"), ("optim", "world_model.optim"),
        ("sampler", "world_model.sampler"), ("train.batch_size", "world_model.batch_size"),
        ("train.autocast", "world_model.autocast"), ("train.rp_transitions", "world_model.rp_transitions"),
        ("logging", "logger"), ("checkpoint.interval", "checkpoint.every_iterations"),
    ],
    "agents": [  # the Goldfish study's flat preset
        ("agents", "study.agents"), ("seeds", "study.seeds"), ("steps", "study.steps"),
        ("eval_every", "study.eval_every"), ("smooth", "study.smooth"), ("workers", "study.workers"),
        ("gamma", "loss.gamma"), ("batch_size", "buffer.batch_size"), ("buffer_size", "buffer.size"),
        ("update_every", "updates.update_every"), ("learning_starts", "updates.learning_starts"),
        ("target_update_steps", "updates.target_update_steps"), ("eps", "exploration.eps"),
    ],
    "study": [("study.uct", "planner.uct")],  # the study's UCT settings are gats-rl gats's
}


def _pop(cfg: dict, dotted: str) -> tuple[bool, Any]:
    *parents, last = dotted.split(".")
    node = cfg
    for part in parents:
        if not isinstance(node.get(part), dict):
            return False, None
        node = node[part]
    if last not in node:
        return False, None
    return True, node.pop(last)


def _put(cfg: dict, dotted: str, value: Any) -> None:
    *parents, last = dotted.split(".")
    node = cfg
    for part in parents:
        node = node.setdefault(part, {})
    node[last] = value


def migrate_config(cfg: dict) -> dict:
    """A copy of ``cfg`` in the current schema: keys of the older GDM (``model``,
    ``train.batch_size``, ``logging``, ``checkpoint.interval``), GATS (``gdm``) and
    Goldfish-study (flat) presets move to their new places; anything else is kept."""
    cfg = copy.deepcopy(cfg)
    for marker, moves in _RENAMED.items():
        if marker not in cfg or (marker == "train" and "world_model" in cfg):
            continue
        if marker == "train" and "model" not in cfg:
            continue
        for old, new in moves:
            found, value = _pop(cfg, old)
            if found:
                _put(cfg, new, value)
    return cfg
