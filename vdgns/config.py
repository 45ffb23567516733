"""Where the defaults live (``conf/``), how configuration files layer, and the command line of
every command.

Every command spells its options as LightningCLI does in ``vdgns.fit``: dots between levels,
underscores inside a name (``--run_id``, ``--data.root``, ``--mlflow.tracking_uri``); the older
dashed spellings (``--run-id``, ``--data-root``, ``--tracking-uri``) are aliases
(:class:`CommandParser`). The options several commands share are defined once here.

``vdgns.fit`` reads the files through LightningCLI (jsonargparse); ``vdgns.evaluate`` and
``vdgns.probe`` read the same files through :func:`layered`, with jsonargparse's rule: a later
file's mapping merges into the earlier ones key by key, any other value (a list included)
replaces the earlier one. A trained run's own configuration is its logged ``config.yaml``
(:func:`vdgns.tracking.run_config`).
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from pathlib import Path

import yaml

from vdgns.errors import UsageError

CONF = Path(__file__).resolve().parents[1] / "conf"
PRESETS = ("paper", "tiny")


class _Options:
    """What :meth:`add_option` adds to: a parser, or a group of its options."""

    def __init__(self, container):
        self.container = container

    def add_option(self, name: str, *aliases: str, **kwargs):
        """``name`` (``--run_id``, ``--data.root``), its dashed spelling where a level is one
        word with underscores (``--run-id``), and ``aliases`` (older spellings); ``kwargs`` as
        ``argparse``'s ``add_argument``."""
        names = [name]
        if name.startswith("--") and "." not in name and "_" in name:
            names.append(name.replace("_", "-"))
        names += [a for a in aliases if a not in names]
        if "." in name and not {"action", "choices", "metavar"} & set(kwargs):
            kwargs["metavar"] = name.rsplit(".", 1)[1].upper()  # the last level: FRAME_LAYERS
        return self.container.add_argument(*names, **kwargs)


class CommandParser(_Options):
    """The command line of a command: a :class:`jsonargparse.ArgumentParser` whose options are
    spelled as ``vdgns.fit``'s (``--run_id``, ``--data.root``, ``--mlflow.tracking_uri``), each
    also accepted in its older dashed spelling (``--run-id``, ``--data-root``,
    ``--tracking-uri``), and whose errors are one :class:`UsageError` line naming the option.

    ``config_file=True`` adds ``--config FILE`` (a YAML file of the command's options, as
    LightningCLI reads one) and ``--print_config``; ``raw_description`` keeps the description's
    line breaks (an examples block). Use :meth:`add_option` for every option so that the dashed
    alias comes with it.
    """

    def __init__(
        self,
        prog: str,
        description: str | None = None,
        config_file: bool = False,
        raw_description: bool = False,
    ):
        import argparse

        from jsonargparse import ActionConfigFile, ArgumentParser

        self.prog = prog
        self.parser = ArgumentParser(
            prog=prog,
            description=description,
            exit_on_error=False,
            **(
                {"formatter_class": argparse.RawDescriptionHelpFormatter} if raw_description else {}
            ),
        )
        super().__init__(self.parser)
        if config_file:
            self.parser.add_argument(
                "--config",
                action=ActionConfigFile,
                help="a YAML file of these options (--print_config writes one)",
            )

    def add_mutually_exclusive_group(self) -> _Options:
        """A group of options of which at most one is given on the command line."""
        return _Options(self.parser.add_mutually_exclusive_group())

    def parse_args(self, argv: list[str] | None = None):
        """The options of ``argv`` as a nested namespace (``args.data.root``); a bad option is
        a :class:`UsageError`: ``--help`` and ``--print_config`` print and exit."""
        import argparse

        try:
            return self.parser.parse_args(argv)
        except argparse.ArgumentError as e:
            raise UsageError(
                f"{self._one_line(str(e))}; `{self.prog} --help` lists every option"
            ) from None

    def _one_line(self, message: str) -> str:
        import difflib

        known = [k for k in self.parser._option_string_actions if k.startswith("--")]
        unknown = re.fullmatch(r"unrecognized arguments: (.*)", message, re.S)
        if unknown:
            bad = []
            tokens = unknown[1].split()
            for token in [t for t in tokens if t.startswith("-")] or tokens:
                close = difflib.get_close_matches(token.split("=")[0], known, n=2, cutoff=0.6)
                bad.append(token + (f" (did you mean {' or '.join(close)}?)" if close else ""))
            message = f"unknown option{'s' if len(bad) > 1 else ''} {', '.join(bad)}"
        required = re.fullmatch(r"the following arguments are required: (.*)", message, re.S)
        if required:
            flags = {a.dest: a.option_strings[0] for a in self.parser._actions if a.option_strings}
            names = [n.strip() for n in required[1].split(",")]
            message = f"{', '.join(flags.get(n, n) for n in names)} is required"
        key = re.match(r'Parser key "([^"]+)"([^:]*):\s*(.*)', message, re.S)
        if key:
            message = f"--{key[1]}{key[2]}: {key[3]}"
        message = re.sub(r"<class '(\w+)'>", r"\1", message)
        return " ".join(message.split())


def boolean(text: str | bool) -> bool:
    """An option's ``true``/``false`` (``--data.verify false``, as jsonargparse spells it)."""
    import argparse

    if isinstance(text, bool):
        return text
    if str(text).lower() not in ("true", "false", "1", "0"):
        raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
    return str(text).lower() in ("true", "1")


def add_tracking_argument(
    parser: CommandParser, experiment: str | None = None, run_name: bool = False
) -> None:
    """``--mlflow.tracking_uri`` (``--tracking-uri``): the MLflow store a command reads or logs
    to; with ``experiment`` (its default) ``--mlflow.experiment`` (``--experiment``), with
    ``run_name`` ``--mlflow.run_name`` (``--run-name``): ``vdgns.fit``'s ``mlflow`` options."""
    from vdgns.tracking import DEFAULT_TRACKING_URI

    parser.add_option(
        "--mlflow.tracking_uri",
        "--tracking-uri",
        default=None,
        metavar="URI",
        help=f"MLflow store (default: $MLFLOW_TRACKING_URI or {DEFAULT_TRACKING_URI})",
    )
    if experiment is not None:
        parser.add_option(
            "--mlflow.experiment",
            "--experiment",
            default=experiment,
            metavar="NAME",
            help=f"MLflow experiment (default: {experiment})",
        )
    if run_name:
        parser.add_option(
            "--mlflow.run_name", "--run-name", default=None, metavar="NAME", help="MLflow run name"
        )


def add_run_arguments(parser: CommandParser) -> None:
    """``--run_id`` (``--run-id``, required) and ``--checkpoint``: the trained run a command
    reads (:func:`vdgns.tracking.load_model`)."""
    parser.add_option(
        "--run_id",
        required=True,
        metavar="ID",
        help="MLflow run of `python -m vdgns.fit` (its model)",
    )
    parser.add_option(
        "--checkpoint", default=None, metavar="PATH", help="a .ckpt of the run instead of its model"
    )


def add_mirror_argument(parser: CommandParser) -> None:
    """``--model.mirror_average BOOL`` (``--mirror-average``): predict with the model's
    ``mirror_average`` switched on or off (:class:`vdgns.models.simulator.Simulator`; it changes
    no weight); default: as the run was trained."""
    parser.add_option(
        "--model.mirror_average",
        "--mirror-average",
        dest="mirror_average",
        type=boolean,
        nargs="?",
        const=True,
        default=None,
        metavar="BOOL",
        help="average every prediction over the state and its mirror image (default: the run's "
        "model.mirror_average)",
    )


def add_data_arguments(
    parser: CommandParser,
    verify: bool = True,
    root: str | None = None,
    aliases: tuple[str, ...] = (),
) -> None:
    """``--data.root`` (``--data-root`` and ``aliases``; default ``root``, else the run's) and,
    with ``verify``, ``--data.verify``: the options of a command that reads a data set."""
    where = root or "the run's data.root"
    parser.add_option(
        "--data.root",
        "--data-root",
        *aliases,
        default=root,
        metavar="DIR",
        help=f"data folder (default: {where})",
    )
    if verify:
        parser.add_option(
            "--data.verify",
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
