"""Shared fixtures: the real `tiny` data set, made once per test session by the real generator."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("TI_LOG_LEVEL", "warn")
os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")

from data_gen.config import apply_overrides, load_preset  # noqa: E402
from data_gen.generate import generate  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def tiny_config(out: Path, *overrides: str) -> dict:
    return apply_overrides(load_preset("tiny"), [f"out={out}", "jobs=1", *overrides])


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory) -> Path:
    """``data/tiny`` made by the generator in a temporary folder (a few seconds)."""
    out = tmp_path_factory.mktemp("data") / "tiny"
    generate(tiny_config(out), progress=False)
    return out
