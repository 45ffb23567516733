"""The noise study with each level on its own pass over the states (A: read, collate, search
and predict once per level, the former path) against the levels together on each batch (B:
`studies.noise_robustness` now, one read, collate and neighbour search per batch), interleaved
rounds in one process, and the largest difference of their numbers.

Usage: python docs/scripts/noise_levels_ab.py RUN_ID DATA_ROOT STRIDE ROUNDS
"""

import sys
import time

import numpy as np
import torch

from vdgns import tracking
from vdgns.data.schema import MATERIALS
from vdgns.evaluate import datamodule_from_run
from vdgns.evaluation import studies
from vdgns.simulate import load_trained_run

run_id, root, stride, rounds = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
uri = tracking.resolve_tracking_uri(None)
trained = load_trained_run(uri, run_id)
model = trained.model.eval()
dm = datamodule_from_run(trained.config, root, verify=False)
ds = dm.dataset("test", stride)
levels = sorted(set(studies.NOISE_LEVELS) | {0.0})


def a():
    out = []
    with studies.evaluating(model):
        table = studies._video_table(model, ds)
        for level in levels:
            noise = dm.noise.scaled(level) if level > 0 else None
            out.append(studies._one_step(model, dm, ds, table, noise, 0, studies.MAX_NODES)[2])
    return np.array(out)


def b():
    return studies.noise_robustness(model, dm, state_stride=stride)


ta, tb = [], []
for _ in range(rounds):
    t = time.perf_counter()
    A = a()
    ta.append(time.perf_counter() - t)
    t = time.perf_counter()
    B = b()
    tb.append(time.perf_counter() - t)
print("levels", levels, "states", len(ds), "threads", torch.get_num_threads())
print("A (levels apart) s:", [round(x, 2) for x in ta])
print("B (levels together) s:", [round(x, 2) for x in tb])
print("B/A per round:", [round(y / x, 3) for x, y in zip(ta, tb)])
mat = ds.material_index[np.arange(len(ds)) // len(ds.frames)]
worst = 0.0
for j in range(len(levels)):
    for i, m in enumerate(MATERIALS):
        if m in B.mse:
            worst = max(worst, abs(B.mse[m][j] / A[j][mat == i].mean() - 1))
print("largest relative difference of a level's material mean:", worst)
