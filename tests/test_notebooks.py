"""Both notebooks run top to bottom, headless, against the tiny data set and tiny real runs."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import mlflow
import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient

from tests.conftest import REPO
from vdgns import compare
from vdgns.evaluation.plots import write_rollout_gif

NOTEBOOKS = REPO / "notebooks"
KERNEL = "vdgns-test"


@pytest.fixture(scope="module")
def kernel(tmp_path_factory) -> Path:
    """A kernel spec that starts *this* Python (the venv's), found through JUPYTER_PATH."""
    root = tmp_path_factory.mktemp("jupyter")
    spec = root / "kernels" / KERNEL
    spec.mkdir(parents=True)
    argv = [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"]
    (spec / "kernel.json").write_text(
        json.dumps({"argv": argv, "display_name": "vdgns test", "language": "python"})
    )
    return root


@pytest.fixture(scope="module")
def store(tiny_runs) -> str:
    """The tiny runs (evaluated, with rollout GIFs) and a comparison run; the tracking URI."""
    runs = tiny_runs
    uri = runs["uri"]
    client = mlflow.MlflowClient(tracking_uri=uri)
    for model in ("vdgns", "baseline"):
        files = [a.path for a in client.list_artifacts(runs[model], "evaluation/rollouts")]
        if not any(p.endswith(".gif") for p in files):  # the callbacks' config has no animation
            xy = np.random.default_rng(0).random((10, 30, 2))
            gif = write_rollout_gif(xy, xy + 0.01, Path(runs["root"]) / f"{model}.gif", stride=2)
            client.log_artifact(runs[model], str(gif), "evaluation/rollouts")
    compare.main(["--tracking-uri", uri])
    return uri


def run_notebook(name: str, tmp_path: Path) -> nbformat.NotebookNode:
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    client = NotebookClient(
        nb, kernel_name=KERNEL, timeout=300, resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()  # raises CellExecutionError, with the cell and traceback, on any error
    return nb


def outputs(nb: nbformat.NotebookNode) -> tuple[str, list[str]]:
    """All printed text and the MIME types of everything displayed."""
    text, mimes = [], []
    for cell in nb.cells:
        for out in cell.get("outputs", []):
            assert out.output_type != "error", out
            if out.output_type == "stream":
                text.append(out.text)
            elif "data" in out:
                mimes += list(out.data)
                text.append(out.data.get("text/markdown", ""))
    return "\n".join(text), mimes


def test_analysis_notebook(store, kernel, tmp_path, monkeypatch):
    monkeypatch.setenv("JUPYTER_PATH", str(kernel))
    monkeypatch.setenv("MLFLOW_TRACKING_URI", store)
    monkeypatch.setenv("VDGNS_EXPERIMENT", "vdgns")
    text, mimes = outputs(run_notebook("analysis.ipynb", tmp_path))
    assert "Ratio VDGNS / Baseline" in text  # Table 1 side by side
    assert "vdgns     run" in text and "baseline  run" in text
    assert "image/gif" in mimes  # the rollout animations
    assert mimes.count("image/png") >= 2  # Figure 1 and the comparison's rollout panel
    assert "comparison run" in text


def test_data_exploration_notebook(tiny_data, kernel, tmp_path, monkeypatch):
    monkeypatch.setenv("JUPYTER_PATH", str(kernel))
    monkeypatch.setenv("VDGNS_DATA", str(tiny_data))
    text, mimes = outputs(run_notebook("data_exploration.ipynb", tmp_path))
    assert f"data set: {tiny_data}" in text and "dataset_hash" in text
    assert "10 photos in" in text
    # histogram, a test trajectory, one per material, the backgrounds
    assert mimes.count("image/png") >= 7
    assert "text/html" in mimes  # the count tables
