"""Where the defaults live (``conf/``) and how configuration files layer, for every command.

``vdgns.fit`` reads the files through LightningCLI (jsonargparse); ``vdgns.evaluate`` and
``vdgns.probe`` read the same files through :func:`layered`, with jsonargparse's rule: a later
file's mapping merges into the earlier ones key by key, any other value (a list included)
replaces the earlier one. A trained run's own configuration is its logged ``config.yaml``
(:func:`vdgns.tracking.run_config`).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import yaml

from vdgns.errors import UsageError

CONF = Path(__file__).resolve().parents[1] / "conf"
PRESETS = ("paper", "tiny")


def boolean(text: str) -> bool:
    """An option's ``true``/``false`` (``--data.verify false``, as jsonargparse spells it)."""
    import argparse

    if text.lower() not in ("true", "false", "1", "0"):
        raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
    return text.lower() in ("true", "1")


def add_tracking_argument(parser) -> None:
    """``--mlflow.tracking_uri`` (``--tracking-uri``): the MLflow store a command reads or logs to."""
    from vdgns.tracking import DEFAULT_TRACKING_URI

    parser.add_argument(
        "--mlflow.tracking_uri",
        "--tracking-uri",
        dest="tracking_uri",
        default=None,
        help=f"MLflow store (default: $MLFLOW_TRACKING_URI or {DEFAULT_TRACKING_URI})",
    )


def add_data_arguments(parser, verify: bool = True) -> None:
    """``--data.root`` (``--data-root``; default: the run's) and, with ``verify``,
    ``--data.verify``: the options of a command that reads a trained run's data set."""
    parser.add_argument(
        "--data.root",
        "--data-root",
        dest="data_root",
        default=None,
        help="data folder (default: the run's data.root)",
    )
    if verify:
        parser.add_argument(
            "--data.verify",
            dest="data_verify",
            type=boolean,
            default=None,
            metavar="BOOL",
            help="check the data files' sha256 against metadata.json (default true, cached per "
            "file version); false trusts them unread",
        )


def fit_files(
    model: str | None, preset: str, extra: Iterable[str | Path | None] = ()
) -> list[Path]:
    """The files ``vdgns.fit --model MODEL --preset PRESET`` layers, in order, then ``extra``
    (a ``--config`` file); ``model=None`` leaves out the model's file."""
    if preset not in PRESETS:
        raise UsageError(f"--preset {preset!r} is not known: choose one of {', '.join(PRESETS)}")
    files = [CONF / "fit" / "default.yaml"]
    if model is not None:
        files.append(CONF / "model" / f"{model}.yaml")
    if (CONF / "fit" / f"{preset}.yaml").exists():
        files.append(CONF / "fit" / f"{preset}.yaml")
    for path in extra:
        if path is None:
            continue
        if not Path(path).is_file():
            raise UsageError(f"--config {path}: no such file")
        files.append(Path(path))
    return files


def _merge(base: dict, update: dict) -> dict:
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def layered(files: Iterable[str | Path]) -> dict:
    """The configuration of ``files`` layered in order (see the module docstring)."""
    cfg: dict = {}
    for path in files:
        cfg = _merge(cfg, yaml.safe_load(Path(path).read_text()) or {})
    return cfg


def section(cfg: dict, *keys: str) -> dict:
    """``cfg[keys[0]][keys[1]]...``, ``{}`` where a key is absent."""
    for key in keys:
        cfg = (cfg or {}).get(key) or {}
    return dict(cfg)
