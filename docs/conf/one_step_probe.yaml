# Table 1 on every test state and, for VDGNS, P of the unseen test videos; no rollouts (the
# second seed of docs/results.md, "Training on the first second"):
#   python -m vdgns.evaluate --run-id ID --config docs/conf/one_step_probe.yaml --limit-test-batches 1
trainer:
  callbacks:
    - class_path: vdgns.evaluation.callbacks.OneStepMSE
      init_args: {state_stride: 1}
    - class_path: vdgns.evaluation.callbacks.EncodingProbe
      init_args: {k: 5, C: 1.0}
