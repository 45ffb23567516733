"""How much does a trained baseline's one-step MSE depend on its P (the one-hot)?
One-step MSE on every n-th test state with the right one-hot, the class mean (0.25 each: no
material information) and a wrong class. Usage: reliance.py RUN_ID ROOT [STRIDE] [CKPT]"""

import sys

import mlflow
import numpy as np
import torch

from vdgns import tracking
from vdgns.data.datamodule import VideoStateDataModule
from vdgns.data.schema import MATERIALS
from vdgns.evaluation import studies

run_id, root = sys.argv[1], sys.argv[2]
stride = int(sys.argv[3]) if len(sys.argv) > 3 else 10
ckpt = sys.argv[4] if len(sys.argv) > 4 else None
uri = "sqlite:///mlflow.db"
run = mlflow.MlflowClient(uri).get_run(run_id)
model = tracking.load_model(uri, run, ckpt).eval()
dm = VideoStateDataModule(root=root)
ds = dm.dataset("test", stride)
states = np.arange(len(ds))
videos = ds.draw_videos(states, np.random.default_rng(0))
onehot = torch.nn.functional.one_hot(torch.from_numpy(ds.material_index), 4).float()
tables = {
    "right": onehot,
    "mean (0.25 each)": torch.full_like(onehot, 0.25),
    "wrong (next class)": onehot.roll(1, 1),
}
mat = ds.material_index[states // len(ds.frames)]
with torch.no_grad():
    for name, table in tables.items():
        mse = studies._state_mse(model, dm, ds, states, videos, table)
        print(
            f"{name:>20}: "
            + "  ".join(f"{m} {mse[mat == i].mean() * 1e8:.2f}" for i, m in enumerate(MATERIALS))
            + "  (x1e-8)"
        )
