# The evaluation callbacks that make the JSON `vdgns.compare` reads, sized for a second
# (conftest.fit_run passes it as `--config`).
trainer:
  callbacks:
    - class_path: vdgns.evaluation.callbacks.OneStepMSE
      init_args: {state_stride: 60}
    - class_path: vdgns.evaluation.callbacks.Rollout
      init_args: {steps: 4, max_trajectories: 4, n_animations: 1, gif_stride: 2}
    - class_path: vdgns.evaluation.callbacks.Figure1
