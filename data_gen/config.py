"""Generator presets: ``conf/data/<name>.yaml``, a ``base:`` preset to inherit from, and
``key.sub=value`` overrides from the command line."""

from __future__ import annotations

import copy
from pathlib import Path

import yaml

CONF_DIR = Path(__file__).resolve().parents[1] / "conf" / "data"
#: Keys that change how a data set is produced, not what it contains (not part of its identity).
RUN_KEYS = ("out", "jobs", "name", "wait")
#: Keys added to the presets after data sets were made with them, with the value that reproduces
#: those data sets (a file whose stored config lacks the key was made with this value).
ADDED_KEYS: dict[str, object] = {"solver.wall_friction": 0.0}


class ConfigError(ValueError):
    """A bad preset, override or value; the message says what is valid."""


def available_presets() -> list[str]:
    return sorted(p.stem for p in CONF_DIR.glob("*.yaml"))


def _deep_merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def load_preset(name_or_path: str) -> dict:
    """The preset ``name_or_path`` (a name in conf/data or a YAML file), with its bases merged."""
    path = Path(name_or_path)
    if not path.suffix:
        path = CONF_DIR / f"{name_or_path}.yaml"
    if not path.exists():
        raise ConfigError(
            f"unknown preset {name_or_path!r}: choose one of {available_presets()} "
            f"(files in {CONF_DIR}) or give the path of a YAML file"
        )
    try:
        cfg = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{path} is not valid YAML: {e}") from None
    base = cfg.pop("base", None)
    return _deep_merge(load_preset(base), cfg) if base else cfg


def _keys(cfg: dict, prefix: str = "") -> list[str]:
    out = []
    for k, v in cfg.items():
        out.append(prefix + k)
        if isinstance(v, dict):
            out += _keys(v, prefix + k + ".")
    return out


def apply_overrides(cfg: dict, overrides: list[str]) -> dict:
    """Apply ``a.b=value`` overrides (value parsed as YAML, type checked against the preset)."""
    cfg = copy.deepcopy(cfg)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form key=value (e.g. seed=3)")
        key, raw = item.split("=", 1)
        value = yaml.safe_load(raw)
        node = cfg
        parts = key.split(".")
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                raise ConfigError(f"unknown key {key!r}; valid keys: {', '.join(_keys(cfg))}")
            node = node[p]
        leaf = parts[-1]
        if leaf not in node:
            raise ConfigError(f"unknown key {key!r}; valid keys: {', '.join(_keys(cfg))}")
        old = node[leaf]
        if old is not None and value is not None and not _same_kind(old, value):
            raise ConfigError(
                f"{key}={raw!r}: expected a value of type {type(old).__name__} (like {old!r})"
            )
        node[leaf] = float(value) if isinstance(old, float) and isinstance(value, int) else value
    return cfg


def _same_kind(old, new) -> bool:
    if isinstance(old, bool) or isinstance(new, bool):
        return isinstance(old, bool) and isinstance(new, bool)
    if isinstance(old, (int, float)):
        return isinstance(new, (int, float)) and not (
            isinstance(old, int) and isinstance(new, float)
        )
    return isinstance(new, type(old))


def identity(cfg: dict) -> dict:
    """The part of the config that defines the data (what is stored in each file)."""
    return {k: v for k, v in cfg.items() if k not in RUN_KEYS}
