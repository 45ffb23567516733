# Every evaluation callback, the tiny preset's sizes made smaller still (seconds), and the
# checkpoint `vdgns.evaluate --checkpoint` reads (test_callbacks.py passes it as `--config`).
# Figure1 comes first on purpose (it must evaluate the others itself), and OneStepMSE also runs
# after every validation.
trainer:
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {monitor: val/loss, save_top_k: 1, filename: best}
    - class_path: vdgns.evaluation.callbacks.Figure1
    - class_path: vdgns.evaluation.callbacks.OneStepMSE
      init_args: {state_stride: 60, every_n_epochs: 1}
    - class_path: vdgns.evaluation.callbacks.Rollout
      init_args: {steps: 10, max_trajectories: 4, frame_stride: 5, n_animations: 2, gif_stride: 2}
    - class_path: vdgns.evaluation.callbacks.NoiseRobustness
      init_args: {levels: [0.0, 0.5, 2.0], state_stride: 100}
    - class_path: vdgns.evaluation.callbacks.LatentSpace
      init_args: {grid_size: 20}
    - class_path: vdgns.evaluation.callbacks.Silhouette
      init_args: {lengths: [5, 20, 80]}
    # the same two on the training videos: logged beside the test ones, not in their place
    - class_path: vdgns.evaluation.callbacks.LatentSpace
      init_args: {grid_size: 20, split: train}
    - class_path: vdgns.evaluation.callbacks.Silhouette
      init_args: {lengths: [80], split: train}
    - class_path: vdgns.evaluation.callbacks.Linearity
      init_args: {n_interp: 3, n_states: 1}
    - class_path: vdgns.evaluation.callbacks.FrictionSweep
      init_args: {state_stride: 100}
    - class_path: vdgns.evaluation.callbacks.EncodingProbe
      init_args: {k: 3, every_n_epochs: 1}
