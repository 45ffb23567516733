"""``python -m data_gen --preset paper [key=value ...]``: make the data sets of a preset.

Examples::

    python -m data_gen --preset tiny                       # seconds, for tests
    python -m data_gen --preset paper --jobs 2             # the paper's train/test/sweep splits
    python -m data_gen --preset paper seed=1 splits.train.per_material=60
    python -m data_gen --preset paper --shard 0/4          # one of 4 machines / array tasks
    python -m data_gen --preset paper --merge              # join the shards
    python -m data_gen --preset tiny --wait                # after the generator already writing data/tiny

One generator writes a folder at a time (a lock on ``<out>/.lock``); another one stops at once,
naming the process that holds it, or with ``--wait`` waits for it.
"""

from __future__ import annotations

import argparse
import sys

from data_gen.config import ConfigError, apply_overrides, available_presets, load_preset
from data_gen.generate import GenerationError, generate, merge, summary_text
from vdgns.config import CommandParser
from vdgns.data.schema import SchemaError


def parse_shard(text: str | tuple[int, int] | list[int]) -> tuple[int, int]:
    if isinstance(text, tuple | list):  # already parsed (jsonargparse checks the value again)
        text = "/".join(str(v) for v in text)
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shard {text!r}: expected I/N, e.g. 0/4") from None
    if not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"--shard {text!r}: need 0 <= I < N")
    return i, n


def build_parser() -> CommandParser:
    p = CommandParser("python -m data_gen", __doc__, raw_description=True)
    p.add_option(
        "--preset", default="paper", help=f"preset name {available_presets()} or a YAML file"
    )
    p.add_option("--out", help="output folder (default: the preset's, e.g. data/paper)")
    p.add_option("--seed", type=int, help="base seed (every trajectory derives its own)")
    p.add_option("--jobs", type=int, help="local worker processes")
    p.add_option(
        "--backgrounds", help="folder of background images (default: the 10 shipped photos)"
    )
    p.add_option("--shard", type=parse_shard, help="make only shard I of N (then --merge)")
    p.add_option("--merge", action="store_true", help="join the parts made by shards")
    p.add_option(
        "--wait",
        action="store_true",
        default=None,
        help="when another generator is writing the same folder, wait for it instead of stopping",
    )
    p.add_option("--quiet", action="store_true", help="no progress bar")
    p.add_option("overrides", nargs="*", metavar="key=value", help="override any preset value")
    return p


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        cfg = load_preset(args.preset)
        named = {
            "out": args.out,
            "seed": args.seed,
            "jobs": args.jobs,
            "wait": args.wait,
            "video.backgrounds": args.backgrounds,
        }
        extra = [f"{k}={v}" for k, v in named.items() if v is not None]
        cfg = apply_overrides(cfg, extra + args.overrides)
        if args.merge:
            merge(cfg)
            summary = {"simulated": 0, "particles": [], "time": 0.0, "sim_time": 0.0}
        else:
            summary = generate(cfg, shard=args.shard, progress=not args.quiet)
        print(summary_text(cfg, summary))
    except (ConfigError, GenerationError, SchemaError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
