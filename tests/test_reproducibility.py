"""Same seed, same data, CPU, deterministic mode: the same losses, step for step."""

from __future__ import annotations

import lightning as L

from vdgns.data.datamodule import VideoStateDataModule
from vdgns.models.simulator import VDGNS


def losses(tiny_data, seed: int, steps: int = 100) -> list[float]:
    L.seed_everything(seed, workers=True)
    dm = VideoStateDataModule(root=str(tiny_data), batch_size=4, seed=seed, video_frames=8)
    model = VDGNS(
        gns={"latent_size": 16, "hidden_size": 16},
        video_encoder={"frame_layers": [32, 16, 16], "lstm_input": 8, "lstm_hidden": 8},
    )
    out: list[float] = []

    class Record(L.Callback):
        def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
            out.append(float(outputs["loss"]))

    trainer = L.Trainer(
        max_steps=steps,
        deterministic=True,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=0,
        callbacks=[Record()],
    )
    trainer.fit(model, datamodule=dm)
    return out


def test_same_seed_same_losses(tiny_data):
    a, b = losses(tiny_data, 0), losses(tiny_data, 0)
    assert len(a) == 100 and a == b  # bit for bit
    assert losses(tiny_data, 1, steps=5) != a[:5]  # and the seed matters
