# The evaluation of docs/results.md, "VDGNS, trained only through the GNS loss":
#   python -m vdgns.evaluate --run-id ID --config docs/conf/issue10_eval.yaml --limit-test-batches 1
trainer:
  callbacks:
    - class_path: vdgns.evaluation.callbacks.OneStepMSE
      init_args: {state_stride: 2}
    - class_path: vdgns.evaluation.callbacks.EncodingProbe
      init_args: {k: 5, C: 1.0}
    - class_path: vdgns.evaluation.callbacks.Silhouette
      init_args: {lengths: [5, 10, 20, 40, 80]}
    - class_path: vdgns.evaluation.callbacks.Silhouette
      init_args: {lengths: [80], split: train}
    - class_path: vdgns.evaluation.callbacks.LatentSpace
      init_args: {quantile: 0.85}
    - class_path: vdgns.evaluation.callbacks.Rollout
      init_args: {start: 100, steps: 300, max_trajectories: 40, frame_stride: 1, escape: null, walls: true, n_animations: 4, gif_stride: 5}
    - class_path: vdgns.evaluation.callbacks.FrictionSweep
      init_args: {state_stride: 10}
