"""Where does a trained video encoder lose the video? Pre-activations of the frame MLP, the LSTM's
input and output spread over the test videos, and P's. Usage: encoder_internals.py CKPT ROOT"""

import sys

import torch

from vdgns.data.datamodule import VideoStateDataModule
from vdgns.evaluation.studies import read_videos
from vdgns.models.simulator import VDGNS

torch.set_num_threads(1)
m = VDGNS.load_from_checkpoint(sys.argv[1], map_location="cpu", weights_only=False).eval()
ds = VideoStateDataModule(root=sys.argv[2], verify=False).dataset("test")
v = torch.from_numpy(read_videos(ds, range(0, ds.n_traj, 3), None))
enc = m.video_encoder
with torch.no_grad():
    x = enc._flat_features(v, torch.float32)
    for i, lin in enumerate(enc.frame_encoder.linears):
        pre = lin(x)
        print(
            f"layer {i}: pre-activation std {pre.std():.2f}, |tanh| > 0.99: {(pre.tanh().abs() > 0.99).float().mean():.2f}"
        )
        x = torch.tanh(pre)
    p = enc(v)
    print("P std per dim", p.std(0).numpy().round(6), "P mean", p.mean(0).numpy().round(4))
    h = enc.lstm(enc.projection(x).reshape(len(v), v.shape[1], -1))[0][:, -1]
    pre = enc.head(h)
    print(
        "head pre-activation std", pre.std(0).numpy().round(4), "mean", pre.mean(0).numpy().round(2)
    )
with torch.no_grad():
    u = enc.projection(x).reshape(len(v), v.shape[1], -1)
    out, (hn, cn) = enc.lstm(u)
    print("LSTM input std over videos (mean over frames)", u.std(0).mean().item())
    print(
        "LSTM output std over videos at frames 0, 10, 20, 40, 79:",
        [round(out[:, t].std(0).mean().item(), 6) for t in (0, 10, 20, 40, 79)],
    )
    print("cell state |c| mean", cn.abs().mean().item(), "output |h| mean", hn.abs().mean().item())
    W = enc.lstm.bias_ih_l0 + enc.lstm.bias_hh_l0
    H = enc.lstm.hidden_size
    print(
        "gate biases i f g o:", [round(W[k * H : (k + 1) * H].mean().item(), 2) for k in range(4)]
    )
