"""Table 1 over training seeds whose runs live in different MLflow stores.

``vdgns.compare --vdgns A B C --baseline X Y Z`` needs every run in one store. Runs trained on
different machines (or in stores since deleted) are combined from *records*: one small JSON file
per run under ``docs/runs/``, holding what the ratio over pairs needs (each material's mean
one-step MSE and its per-trajectory sums and state counts, from the run's
``evaluation/one_step.json``) with the run id, model, seed, code version and data set hash.

    # write a record of an evaluated run (from the store it lives in)
    python docs/scripts/seed_records.py export RUN_ID --out docs/runs/NAME.json
    # the ratio of the seeds' means, with the interval vdgns.compare --vdgns A B --baseline X Y gives
    python docs/scripts/seed_records.py table --vdgns V0.json V1.json --baseline B0.json B1.json

A record may hold means only (``"trajectories"`` absent, e.g. a run whose store was lost, its
means copied from docs/results.md): the interval then draws the pairs only
(:func:`vdgns.evaluation.metrics.pairs_ratio`).
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from vdgns import tracking
from vdgns.compare import ONE_STEP, _read_json
from vdgns.config import CommandParser, add_tracking_argument
from vdgns.evaluation.metrics import pairs_ratio, pairs_to_markdown

KEEP = ("mean", "ci_low", "ci_high", "n_trajectories", "trajectories")


def export(run_id: str, seed: int | None, out: Path, tracking_uri: str | None) -> None:
    import mlflow

    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    uri = tracking.resolve_tracking_uri(tracking_uri)
    run = tracking.get_run(uri, run_id)
    with tempfile.TemporaryDirectory() as tmp:
        one = _read_json(mlflow.MlflowClient(tracking_uri=uri), run_id, ONE_STEP, tmp)
    tags = run.data.tags
    if seed is None:  # the training seed the run recorded (vdgns.fit's --seed_everything)
        seed = run.data.params.get("seed_everything", tags.get("seed"))
        seed = None if seed in (None, "None") else int(seed)
    record = {
        "run_id": run_id,
        "model": tags.get("model"),
        "seed": seed,
        "code_version": tags.get("code_version"),
        "dataset_hash": tags.get("dataset_hash"),
        "one_step": {
            m: {k: row[k] for k in KEEP if k in row}
            for m, row in one.items()
            if isinstance(row, dict) and "mean" in row
        },
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = out.with_suffix(".tmp")
    tmp_out.write_text(json.dumps(record, indent=1) + "\n")
    tmp_out.replace(out)
    print(f"{out}: {record['model']} run {run_id}, seed {seed}")


def load(path: str) -> dict:
    try:
        record = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"{path}: not a readable record ({e}); write one with `export`") from None
    if not isinstance(record.get("one_step"), dict) or "model" not in record:
        raise SystemExit(f"{path}: no 'one_step' table or 'model': not a record of this script")
    return record


def table(pairs: list[tuple[str, str]]) -> None:
    records = [(load(v), load(b)) for v, b in pairs]
    for (v, b), (pv, pb) in zip(records, pairs):
        if v["model"] != "vdgns" or b["model"] != "baseline":
            raise SystemExit(
                f"{pv} / {pb}: --vdgns takes VDGNS records and --baseline baseline records "
                f"(these are {v['model']} and {b['model']})"
            )
        if v.get("seed") != b.get("seed"):
            print(f"WARNING: {pv} is seed {v.get('seed')}, {pb} seed {b.get('seed')}\n")
    hashes = {r.get("dataset_hash") for pair in records for r in pair} - {None}
    if len(hashes) > 1:
        print(f"WARNING: the records come from {len(hashes)} different data sets: {hashes}\n")
    materials = [m for m in records[0][0]["one_step"] if all(
        m in r["one_step"] for pair in records for r in pair)]  # fmt: skip
    result = {
        m: pairs_ratio([(v["one_step"][m], b["one_step"][m]) for v, b in records])
        for m in materials
    }
    labels = [str(v.get("seed", i)) for i, (v, _) in enumerate(records)]  # the table's columns
    for label, (v, b) in zip(labels, records):
        print(
            f"pair {label}: seed {v.get('seed')}, VDGNS {v['run_id'][:8]}, baseline {b['run_id'][:8]}"
        )
    print()
    print(pairs_to_markdown(result, labels))


def main(argv: list[str] | None = None) -> None:
    p = CommandParser(
        prog="python docs/scripts/seed_records.py", description=__doc__.split("\n")[0]
    )
    p.add_option("action", choices=["export", "table"], help="export a run's record, or the table")
    p.add_option("run_id", nargs="?", help="export: the evaluated run")
    p.add_option(
        "--seed", type=int, help="export: the run's training seed (default: the one it recorded)"
    )
    p.add_option("--out", type=Path, help="export: the record to write")
    p.add_option("--vdgns", nargs="+", metavar="RECORD", help="table: the VDGNS records")
    p.add_option("--baseline", nargs="+", metavar="RECORD",
                 help="table: the baseline records, the i-th pairs with the i-th --vdgns")  # fmt: skip
    add_tracking_argument(p)
    args = p.parse_args(argv)
    if args.action == "export":
        if not (args.run_id and args.out):
            p.error("export needs RUN_ID and --out")
        export(args.run_id, args.seed, args.out, args.mlflow.tracking_uri)
    else:
        if not args.vdgns or len(args.vdgns) != len(args.baseline or []):
            p.error("table needs --vdgns and --baseline records, as many of each (one per seed)")
        table(list(zip(args.vdgns, args.baseline)))


if __name__ == "__main__":
    main()
