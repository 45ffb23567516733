"""``python -m vdgns.compare [--vdgns RUN_ID] [--baseline RUN_ID] [--mlflow.experiment vdgns]``

Puts a VDGNS run and a baseline run side by side, as the paper's Table 1 and the top-middle panel
of Figure 1, from the evaluation each run logged (``evaluation/one_step.json`` and
``evaluation/rollout.json``, written by the evaluation callbacks at the end of ``vdgns.fit`` or by
``python -m vdgns.evaluate``). By default the latest FINISHED run of each model in the experiment.

The comparison is logged as a new MLflow run of the same experiment (tag ``kind=comparison``):
``comparison/table1.md``, ``comparison/table1.csv``, ``comparison/comparison.json``,
``comparison/rollout_error.png`` and the metrics ``compare/ratio/<material>`` (VDGNS / baseline
one-step MSE) with ``compare/ratio_ci_low|high/<material>``, its 95 % interval from a paired
bootstrap over the test trajectories (when both runs were evaluated on the same ones); with the VDGNS run's ``eval/encoding/*`` and ``eval/friction_pc1_spearman`` (how
well P tells the material of unseen videos) also ``comparison/encoding.md`` and
``compare/encoding_<name>``, ``compare/friction_pc1_spearman`` (n/a for the baseline). Examples::

Several pairs (``--vdgns A B C --baseline X Y Z``: one pair per training seed, paired in that
order) give Table 1 over the pairs: each model's mean over its runs, the ratio of those means
with a 95 % interval from a bootstrap over the pairs and, within them, the test trajectories
(:func:`vdgns.evaluation.metrics.pairs_ratio`), and every pair's own ratio, logged as
``comparison/pairs.md``, ``comparison/pairs.json``, ``compare/pairs_ratio[_ci_low|_ci_high]/<material>``
and ``compare/ratio/<material>`` at step i for the i-th pair. Examples::

    python -m vdgns.compare
    python -m vdgns.compare --vdgns 1f2e... --baseline 9c8b... --mlflow.tracking_uri sqlite:///mlflow.db
    python -m vdgns.compare --vdgns 1f2e... 77aa... --baseline 9c8b... 0d3c...   # two seeds
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vdgns import tracking
from vdgns.config import CommandParser, add_tracking_argument
from vdgns.errors import UsageError
from vdgns.tracking import TrackingError

ONE_STEP = "evaluation/one_step.json"
ROLLOUT = "evaluation/rollout.json"
#: Table 1 prints one-step MSE in units of 1e-8.
SCALE = 1e-8
#: The two sides of a comparison: model tag -> label on tables and figures.
LABELS = {"vdgns": "VDGNS", "baseline": "Baseline"}
#: How well P tells the material of unseen videos (``vdgns.evaluation.callbacks.EncodingProbe``,
#: ``FrictionSweep``): row label -> the run metric. The baseline has no P: n/a.
ENCODING_ROWS = {
    "linear probe accuracy, test videos": "eval/encoding/linear_acc_test",
    "linear probe accuracy, training videos": "eval/encoding/linear_acc_train",
    "k-NN accuracy, test videos": "eval/encoding/knn_acc_test",
    "silhouette, test videos": "eval/encoding/silhouette_test",
    "silhouette, training videos": "eval/encoding/silhouette_train",
    "chance (most common test material)": "eval/encoding/chance",
    "share of P's variance between materials, test videos": "eval/encoding/material_share_test",
    "share of P's variance between backgrounds, test videos": "eval/encoding/background_share_test",
    "friction sweep: Spearman rho, PC 1 vs angle": "eval/friction_pc1_spearman",
}


class MissingEvaluation(TrackingError):
    """A run without (or with broken) evaluation artifacts; the message says how to make them."""


@dataclass
class Evaluation:
    """What one run's evaluation artifacts hold."""

    run_id: str
    model: str
    one_step: dict[str, dict[str, float]]  # {material: {"mean", "std", "ci95", "count"[, ...]}}
    time: np.ndarray | None  # (T,) seconds of the rollout frames, None without a rollout
    rollout: dict[str, dict[str, Any]]  # {material: {"mean", "std", "ci95": (T,), "count", ...}}
    metrics: dict[str, float] = field(default_factory=dict)  # the run's latest metric values
    walls: bool | None = None  # the rollouts' integrator walls (None: not recorded, older runs)
    mirror_average: bool = False  # the run's model.mirror_average (absent: trained before it)


@dataclass
class Comparison:
    """The result of :func:`compare`: the two runs, Table 1 side by side, the new run's id."""

    vdgns: Evaluation
    baseline: Evaluation
    table: dict[str, dict[str, float]]  # :func:`vdgns.evaluation.metrics.compare_tables`
    markdown: str
    dataset_hashes: tuple[str, str]
    run_id: str | None = None
    #: :data:`ENCODING_ROWS` metric -> {"vdgns": value, "baseline": value}, None where absent
    encoding: dict[str, dict[str, float | None]] = field(default_factory=dict)

    @property
    def same_dataset(self) -> bool:
        return self.dataset_hashes[0] == self.dataset_hashes[1]


# --------------------------------------------------------------------------- finding runs


def find_run(uri: str, experiment: str, model: str, run_id: str | None = None):
    """The run ``run_id`` (checked to be a ``model`` run), or the latest FINISHED one of ``model``."""
    if run_id:
        run = tracking.get_run(uri, run_id)
        tag = run.data.tags.get("model")
        if tag != model:
            what = (
                f"a {tag} run" if tag else f"not a training run (kind={run.data.tags.get('kind')})"
            )
            raise TrackingError(
                f"run {run_id} is {what}, but --{model} needs a {model} run: pass the run id "
                f"of a `python -m vdgns.fit --model {model}` run"
            )
        if run.info.status != "FINISHED":
            print(f"note: run {run_id} ({model}) has status {run.info.status}", file=sys.stderr)
        return run
    run = tracking.latest_run(uri, experiment, model, finished_only=True)
    if run is None:
        raise TrackingError(
            f"no FINISHED {model} run in experiment {experiment!r} of {uri}: train one with "
            f"`python -m vdgns.fit --model {model}`, or pass --{model} RUN_ID "
            f"(and --mlflow.experiment / --mlflow.tracking_uri if it lives elsewhere)"
        )
    return run


def _read_json(client, run_id: str, path: str, dst: str, required: bool = True) -> dict | None:
    """The JSON artifact ``path`` of a run; if absent MissingEvaluation (or None if not required)."""
    parent, name = path.rsplit("/", 1)
    names = {a.path for a in client.list_artifacts(run_id, parent)}
    if path not in names:
        if not required:
            return None
        errors = {a.path for a in client.list_artifacts(run_id, f"{parent}/errors")}
        failed = f"{parent}/errors/{name.removesuffix('.json')}.txt"
        why = f" (its evaluation failed: see {failed})" if failed in errors else ""
        raise MissingEvaluation(
            f"run {run_id} has no {path}{why}: evaluate it with "
            f"`python -m vdgns.evaluate --run_id {run_id}`"
        )
    local = client.download_artifacts(run_id, path, dst)
    try:
        return json.loads(Path(local).read_text())
    except json.JSONDecodeError as e:
        raise MissingEvaluation(
            f"run {run_id}: {path} is not valid JSON ({e}); re-evaluate it with "
            f"`python -m vdgns.evaluate --run_id {run_id}`"
        ) from None


def load_evaluation(uri: str, run) -> Evaluation:
    """Read ``evaluation/one_step.json`` (required) and ``evaluation/rollout.json`` of a run."""
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=uri)
    run_id = run.info.run_id
    with tempfile.TemporaryDirectory() as tmp:
        one = _read_json(client, run_id, ONE_STEP, tmp)
        roll = _read_json(client, run_id, ROLLOUT, tmp, required=False)
    if roll is None:
        print(f"note: run {run_id} has no {ROLLOUT}: no rollout curves for it", file=sys.stderr)
        roll = {}
    model = str(one.get("model") or run.data.tags.get("model", "?"))
    one_step = {m: v for m, v in one.items() if isinstance(v, dict)}
    for m, row in one_step.items():
        if not {"mean", "std", "ci95"} <= set(row):
            raise MissingEvaluation(
                f"run {run_id}: {ONE_STEP} entry {m!r} lacks mean/std/ci95 (has {sorted(row)}); "
                f"re-evaluate with `python -m vdgns.evaluate --run_id {run_id}`"
            )
    if not one_step:
        raise MissingEvaluation(
            f"run {run_id}: {ONE_STEP} holds no material; re-evaluate with "
            f"`python -m vdgns.evaluate --run_id {run_id}`"
        )
    materials = roll.get("materials") or {}
    time = np.asarray(roll["time"], dtype=float) if "time" in roll else None
    rollout = {
        m: {
            **s,
            **{
                k: np.asarray(s[k], dtype=float)
                for k in ("mean", "std", "ci95", "ci_low", "ci_high")
                if k in s
            },
        }
        for m, s in materials.items()
    }
    walls = roll.get("walls")
    mirror = run.data.params.get("model.mirror_average", "False").lower() == "true"
    return Evaluation(
        run_id, model, one_step, time, rollout, dict(run.data.metrics),
        None if walls is None else bool(walls), mirror,
    )  # fmt: skip


# --------------------------------------------------------------------------- the comparison


def common_time(evaluations: Sequence[Evaluation]) -> np.ndarray | None:
    """The rollout time axis the runs share (the shortest one, when the others extend it)."""
    if not evaluations or any(e.time is None or not e.rollout for e in evaluations):
        return None
    n = min(len(e.time) for e in evaluations)
    first = evaluations[0]
    for e in evaluations[1:]:
        if not np.allclose(first.time[:n], e.time[:n]):
            raise MissingEvaluation(
                f"the rollouts of runs {first.run_id} and {e.run_id} have different time axes "
                f"({first.time[0]:.2f}..{first.time[-1]:.2f} s vs {e.time[0]:.2f}..{e.time[-1]:.2f}"
                f" s): evaluate both with the same settings (`python -m vdgns.evaluate --run_id ID`)"
            )
    return first.time[:n]


def rollout_panel(evaluations: Sequence[Evaluation]) -> dict[str, Any] | None:
    """Arguments of :func:`vdgns.evaluation.plots.plot_rollout_error` for several runs, or None.

    ``{"summaries": {label: summary}, "time": (T,)}`` on the runs' common time axis, labelled
    "VDGNS" / "Baseline"; None when a run has no rollout curves.
    """
    time = common_time(evaluations)
    if time is None:
        return None
    n = len(time)
    summaries = {
        LABELS.get(e.model, e.model): {
            m: {k: (v[:n] if isinstance(v, np.ndarray) else v) for k, v in s.items()}
            for m, s in e.rollout.items()
        }
        for e in evaluations
    }
    return {"summaries": summaries, "time": time}


def rollout_figure(a: Evaluation, b: Evaluation, band: str = "ci95"):
    """Both models' rollout error curves on one figure (paper Figure 1, top middle), or None."""
    from vdgns.evaluation.plots import plot_rollout_error

    panel = rollout_panel([a, b])
    return None if panel is None else plot_rollout_error(**panel, band=band)


def build_comparison(a: Evaluation, b: Evaluation, hashes: tuple[str, str]) -> Comparison:
    from vdgns.evaluation.metrics import compare_tables, comparison_to_markdown

    table = compare_tables(a.one_step, b.one_step)
    if not table:
        raise MissingEvaluation(
            f"runs {a.run_id} and {b.run_id} share no material in {ONE_STEP} "
            f"({sorted(a.one_step)} vs {sorted(b.one_step)})"
        )
    encoding = {
        key: {e.model: e.metrics.get(key) for e in (a, b)} for key in ENCODING_ROWS.values()
    }
    markdown = comparison_to_markdown(table, scale=SCALE)
    return Comparison(a, b, table, markdown, hashes, encoding=encoding)


def encoding_markdown(cmp: Comparison) -> str | None:
    """The :data:`ENCODING_ROWS` of both runs as Markdown (n/a where a run has no value);
    None when the VDGNS run logged none of them (evaluated before they existed)."""
    if all(v.get("vdgns") is None for v in cmp.encoding.values()):
        return None

    def cell(x: float | None) -> str:
        return "n/a" if x is None or not math.isfinite(x) else f"{x:.3g}"

    lines = [
        "| P of unseen videos | VDGNS | Baseline |",
        "|---|---|---|",
        *(
            f"| {label} | {cell(cmp.encoding[key].get('vdgns'))} | "
            f"{cell(cmp.encoding[key].get('baseline'))} |"
            for label, key in ENCODING_ROWS.items()
        ),
    ]
    note = (
        "\nClassifiers fitted on the training videos' P, scored on the test videos' (never "
        "seen in training); the baseline is fed the one-hot class, it has no P to read.\n"
    )
    return "\n".join(lines) + "\n" + note


def _finite(x: float) -> bool:
    return x is not None and math.isfinite(x)


def log_comparison(uri: str, experiment: str, cmp: Comparison, vdgns_run, baseline_run) -> str:
    """Log ``cmp`` as a new run of ``experiment``; returns its id."""
    from mlflow.entities import Metric

    from vdgns.evaluation.metrics import COMPARISON_CSV_COLUMNS, table_to_csv

    vh, bh = cmp.dataset_hashes
    preset = vdgns_run.data.tags.get("preset", "")
    tags = {
        "kind": "comparison",
        "vdgns_run": cmp.vdgns.run_id,
        "baseline_run": cmp.baseline.run_id,
        "dataset_hash": vh if cmp.same_dataset else f"mismatch:{vh}/{bh}",
        "vdgns_dataset_hash": vh,
        "baseline_dataset_hash": bh,
        "dataset_mismatch": str(not cmp.same_dataset).lower(),
        "preset": preset,
        "code_version": _code_version(),
        "rollout_walls": "/".join(
            "unknown" if w is None else str(w).lower()
            for w in (cmp.vdgns.walls, cmp.baseline.walls)
        ),
        "mirror_average": f"{cmp.vdgns.mirror_average}/{cmp.baseline.mirror_average}".lower(),
    }
    with _new_run(uri, experiment, tags, f"compare-{preset or 'runs'}") as (client, run):
        run_id = run.info.run_id
        client.log_text(run_id, cmp.markdown, "comparison/table1.md")
        client.log_text(
            run_id, table_to_csv(cmp.table, COMPARISON_CSV_COLUMNS), "comparison/table1.csv"
        )
        payload = {
            "vdgns_run": cmp.vdgns.run_id,
            "baseline_run": cmp.baseline.run_id,
            "dataset_hashes": list(cmp.dataset_hashes),
            "table": cmp.table,
            "encoding": cmp.encoding,
        }
        client.log_text(run_id, json.dumps(payload, indent=2), "comparison/comparison.json")
        enc_md = encoding_markdown(cmp)
        if enc_md is not None:
            client.log_text(run_id, enc_md, "comparison/encoding.md")
        fig = rollout_figure(cmp.vdgns, cmp.baseline)
        if fig is not None:
            client.log_figure(run_id, fig, "comparison/rollout_error.png")
        else:
            print("note: no rollout curves in one of the runs: no rollout_error.png")
        now = int(run.info.start_time)
        metrics = []
        for m, row in cmp.table.items():
            for key, name in (
                ("ratio", "ratio"), ("ratio_ci_low", "ratio_ci_low"),
                ("ratio_ci_high", "ratio_ci_high"), ("vdgns", "vdgns"), ("baseline", "baseline"),
            ):  # fmt: skip
                if _finite(row[key]):
                    metrics.append(Metric(f"compare/{name}/{m}", float(row[key]), now, 0))
        for key, values in cmp.encoding.items():
            v = values.get("vdgns")
            if _finite(v):
                name = key.removeprefix("eval/").replace("/", "_")
                metrics.append(Metric(f"compare/{name}", float(v), now, 0))
        client.log_batch(run_id, metrics=metrics)
    return run_id


@contextlib.contextmanager
def _new_run(uri: str, experiment: str, tags: dict[str, str], name: str):
    """``(client, run)`` of a new run of ``experiment`` (made if missing): FINISHED when the
    block ends, FAILED if it raises."""
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    exp_id = exp.experiment_id if exp is not None else client.create_experiment(experiment)
    run = client.create_run(exp_id, tags=tags, run_name=name)
    try:
        yield client, run
    except BaseException:
        client.set_terminated(run.info.run_id, "FAILED")
        raise
    client.set_terminated(run.info.run_id, "FINISHED")


def _code_version() -> str:
    from vdgns.tracking.version import code_version

    return code_version()


def compare(
    tracking_uri: str | None = None,
    experiment: str = "vdgns",
    vdgns_run: str | None = None,
    baseline_run: str | None = None,
    log: bool = True,
) -> Comparison:
    """Compare a VDGNS and a baseline run (default: the latest finished ones); log it if ``log``."""
    uri = tracking.resolve_tracking_uri(tracking_uri)
    tracking.configure_client()
    tracking.prepare_store(uri)
    vrun = find_run(uri, experiment, "vdgns", vdgns_run)
    brun = find_run(uri, experiment, "baseline", baseline_run)
    hashes = (
        vrun.data.tags.get("dataset_hash", "unknown"),
        brun.data.tags.get("dataset_hash", "unknown"),
    )
    cmp = build_comparison(load_evaluation(uri, vrun), load_evaluation(uri, brun), hashes)
    if not cmp.same_dataset:
        bar = "!" * 78
        print(
            f"{bar}\nWARNING: the runs were trained on DIFFERENT data sets: vdgns run "
            f"{vrun.info.run_id} has dataset_hash {hashes[0]}, baseline run {brun.info.run_id} "
            f"has {hashes[1]}.\nThe numbers below do not compare like with like.\n{bar}",
            file=sys.stderr,
        )
    walls = (cmp.vdgns.walls, cmp.baseline.walls)
    if walls[0] is not None and walls[1] is not None and walls[0] != walls[1]:
        print(
            f"WARNING: the rollouts differ in their integrator walls (vdgns run: walls="
            f"{walls[0]}, baseline run: walls={walls[1]}): the rollout curves do not compare like "
            f"with like; re-evaluate one with the other's `walls` "
            f"(`python -m vdgns.evaluate --run_id ID`)",
            file=sys.stderr,
        )
    mirror = (cmp.vdgns.mirror_average, cmp.baseline.mirror_average)
    if mirror[0] != mirror[1]:
        print(
            f"WARNING: one run predicts mirror-averaged and the other does not (vdgns run: "
            f"model.mirror_average={mirror[0]}, baseline run: {mirror[1]}): Table 1 and the "
            f"rollouts do not compare like with like; train both with the same option",
            file=sys.stderr,
        )
    if log:
        cmp.run_id = log_comparison(uri, experiment, cmp, vrun, brun)
    return cmp


# --------------------------------------------------------------------------- several pairs


@dataclass
class PairsComparison:
    """The result of :func:`compare_pairs`: every pair's :class:`Comparison` (not logged on its
    own) and ``{material: metrics.pairs_ratio(...)}`` over them."""

    pairs: list[Comparison]
    table: dict[str, dict[str, Any]]
    markdown: str
    run_id: str | None = None


def compare_pairs(
    tracking_uri: str | None,
    experiment: str,
    vdgns_runs: Sequence[str],
    baseline_runs: Sequence[str],
    log: bool = True,
) -> PairsComparison:
    """Table 1 over several VDGNS/baseline pairs (the i-th VDGNS run with the i-th baseline
    run, e.g. one pair per training seed); logged as one comparison run if ``log``."""
    from vdgns.evaluation.metrics import pairs_ratio, pairs_to_markdown

    if len(vdgns_runs) != len(baseline_runs) or not vdgns_runs:
        raise UsageError(
            f"--vdgns has {len(vdgns_runs)} runs and --baseline {len(baseline_runs)}: give one "
            f"baseline run per VDGNS run, in the same order (the i-th with the i-th, e.g. seed "
            f"by seed)"
        )
    uri = tracking.resolve_tracking_uri(tracking_uri)
    tracking.configure_client()
    tracking.prepare_store(uri)
    runs, pairs = [], []
    for v_id, b_id in zip(vdgns_runs, baseline_runs):
        vrun = find_run(uri, experiment, "vdgns", v_id)
        brun = find_run(uri, experiment, "baseline", b_id)
        hashes = tuple(r.data.tags.get("dataset_hash", "unknown") for r in (vrun, brun))
        runs += [vrun, brun]
        pairs.append(
            build_comparison(load_evaluation(uri, vrun), load_evaluation(uri, brun), hashes)
        )
    hashes = {r.data.tags.get("dataset_hash", "unknown") for r in runs}
    if len(hashes) > 1:
        print(
            f"WARNING: the runs were trained on {len(hashes)} DIFFERENT data sets "
            f"(dataset_hash {', '.join(sorted(hashes))}): the pairs do not compare like with like",
            file=sys.stderr,
        )
    materials = [m for m in pairs[0].table if all(m in c.table for c in pairs)]
    table = {
        m: pairs_ratio([(c.vdgns.one_step[m], c.baseline.one_step[m]) for c in pairs])
        for m in materials
    }
    labels = [f"{i + 1}" for i in range(len(pairs))]
    cmp = PairsComparison(pairs, table, pairs_to_markdown(table, labels, scale=SCALE))
    if log:
        cmp.run_id = _log_pairs(uri, experiment, cmp, runs, len(hashes) > 1)
    return cmp


def _log_pairs(uri: str, experiment: str, cmp: PairsComparison, runs, mismatch: bool) -> str:
    from mlflow.entities import Metric

    preset = runs[0].data.tags.get("preset", "")
    tags = {
        "kind": "comparison",
        "vdgns_runs": ",".join(c.vdgns.run_id for c in cmp.pairs),
        "baseline_runs": ",".join(c.baseline.run_id for c in cmp.pairs),
        "pairs": str(len(cmp.pairs)),
        "dataset_hash": runs[0].data.tags.get("dataset_hash", "unknown"),
        "dataset_mismatch": str(mismatch).lower(),
        "preset": preset,
        "code_version": _code_version(),
    }
    name = f"compare-{preset or 'runs'}-{len(cmp.pairs)}-pairs"
    with _new_run(uri, experiment, tags, name) as (client, run):
        run_id = run.info.run_id
        client.log_text(run_id, cmp.markdown, "comparison/pairs.md")
        payload = {
            "pairs": [[c.vdgns.run_id, c.baseline.run_id] for c in cmp.pairs],
            "table": cmp.table,
            "per_pair": [c.table for c in cmp.pairs],
        }
        client.log_text(run_id, json.dumps(payload, indent=2), "comparison/pairs.json")
        now = int(run.info.start_time)
        metrics = []
        for m, row in cmp.table.items():
            for key in ("ratio", "ci_low", "ci_high"):
                if _finite(row[key]):
                    name = "pairs_ratio" if key == "ratio" else f"pairs_ratio_{key}"
                    metrics.append(Metric(f"compare/{name}/{m}", row[key], now, 0))
            for i, c in enumerate(cmp.pairs):
                for key in ("ratio", "vdgns", "baseline"):
                    if _finite(c.table[m][key]):
                        metrics.append(Metric(f"compare/{key}/{m}", c.table[m][key], now, i))
        client.log_batch(run_id, metrics=metrics)
    return run_id


# --------------------------------------------------------------------------- command line


def _parser() -> CommandParser:
    p = CommandParser(
        "python -m vdgns.compare",
        "Table 1 and the rollout-error panel of a VDGNS run beside a baseline run, "
        "logged as a new MLflow run (kind=comparison).",
        config_file=True,
    )
    p.add_option(
        "--vdgns",
        metavar="RUN_ID",
        nargs="+",
        help="VDGNS run (default: latest FINISHED); several: one per pair, with as many --baseline",
    )
    p.add_option(
        "--baseline",
        metavar="RUN_ID",
        nargs="+",
        help="baseline run (default: latest FINISHED); several: the i-th pairs with the i-th --vdgns",
    )
    add_tracking_argument(p, experiment="vdgns")
    return p


def parse_args(argv: list[str] | None = None):
    return _parser().parse_args(argv)


def main(argv: list[str] | None = None) -> str | None:
    """Run the comparison, print Table 1 (x1e-8) and the new run; returns the new run id."""
    args = parse_args(argv)
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    uri = tracking.resolve_tracking_uri(args.mlflow.tracking_uri)
    vdgns_runs, baseline_runs = args.vdgns or [], args.baseline or []
    if len(vdgns_runs) > 1 or len(baseline_runs) > 1:
        return _main_pairs(uri, args.mlflow.experiment, vdgns_runs, baseline_runs)
    first = vdgns_runs[0] if vdgns_runs else None
    cmp = compare(uri, args.mlflow.experiment, first, baseline_runs[0] if baseline_runs else None)
    print(
        f"Table 1: one-step MSE [x{SCALE:g}], VDGNS run {cmp.vdgns.run_id} vs baseline run "
        f"{cmp.baseline.run_id}\n"
    )
    print(cmp.markdown)
    enc_md = encoding_markdown(cmp)
    if enc_md is None:
        print(
            f"note: VDGNS run {cmp.vdgns.run_id} has no eval/encoding/* metrics (P of unseen "
            f"videos): `python -m vdgns.evaluate --run_id {cmp.vdgns.run_id}` logs them\n"
        )
    else:
        print(enc_md)
    if not cmp.same_dataset:
        print("WARNING: different data sets (dataset_hash): see above.\n")
    import mlflow

    exp = mlflow.MlflowClient(tracking_uri=uri).get_run(cmp.run_id).info.experiment_id
    print(f"comparison run {cmp.run_id} in experiment {args.mlflow.experiment!r} [{uri}]")
    print(f"  browse: {tracking.ui_command(uri)}  ->  #/experiments/{exp}/runs/{cmp.run_id}")
    return cmp.run_id


def _main_pairs(uri: str, experiment: str, vdgns_runs, baseline_runs) -> str | None:
    import mlflow

    cmp = compare_pairs(uri, experiment, vdgns_runs, baseline_runs)
    print(f"Table 1 over {len(cmp.pairs)} pairs: one-step MSE [x{SCALE:g}]\n")
    for i, c in enumerate(cmp.pairs):
        print(f"  pair {i + 1}: VDGNS run {c.vdgns.run_id}, baseline run {c.baseline.run_id}")
    print("\n" + cmp.markdown)
    exp = mlflow.MlflowClient(tracking_uri=uri).get_run(cmp.run_id).info.experiment_id
    print(f"comparison run {cmp.run_id} in experiment {experiment!r} [{uri}]")
    print(f"  browse: {tracking.ui_command(uri)}  ->  #/experiments/{exp}/runs/{cmp.run_id}")
    return cmp.run_id


def cli_main(argv: list[str] | None = None) -> int:
    """``main`` with user errors as one line on stderr and exit status 2."""
    from vdgns.errors import run_main

    return run_main(main, argv)


if __name__ == "__main__":
    sys.exit(cli_main())
