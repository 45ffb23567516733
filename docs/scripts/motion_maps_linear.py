"""How much of the material do a video's motion maps carry, without any learning?

A logistic regression on three summaries of where each video's pixels change (the per-frame
count of changed pixels, the time-summed change map averaged over 4x4 blocks, and the number of
changed rows and columns per frame), fitted on the training videos, scored on the test videos.
Usage: python docs/scripts/motion_maps_linear.py data/paper
"""

import sys

import h5py
import numpy as np
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from vdgns.data.schema import MATERIALS


def features(path: str) -> tuple[np.ndarray, np.ndarray]:
    x, y = [], []
    with h5py.File(path, "r") as f:
        for k in sorted(f.keys()):
            video = f[k]["video"][()].astype(np.int16)
            moved = np.abs(np.diff(video, axis=0)).sum(-1) > 0  # (F - 1, 64, 64)
            n = len(moved)
            counts = moved.reshape(n, -1).sum(1)
            blocks = moved.reshape(n, 16, 4, 16, 4).sum((0, 2, 4)).ravel()
            rows, cols = moved.any(axis=2).sum(1), moved.any(axis=1).sum(1)
            x.append(np.concatenate([np.log1p(counts), np.log1p(blocks), rows, cols]))
            y.append(MATERIALS.index(str(f[k].attrs["material"])))
    return np.array(x, dtype=float), np.array(y)


if __name__ == "__main__":
    root = sys.argv[1]
    x_train, y_train = features(f"{root}/train.h5")
    x_test, y_test = features(f"{root}/test.h5")
    for c in (0.01, 0.1, 1.0):
        clf = make_pipeline(StandardScaler(), LogisticRegression(C=c, max_iter=5000))
        clf.fit(x_train, y_train)
        print(
            f"C={c}: train {clf.score(x_train, y_train):.3f}  test {clf.score(x_test, y_test):.3f}"
        )
