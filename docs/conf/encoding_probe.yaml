# P of the unseen test videos only (EncodingProbe, silhouettes), for a checkpoint mid-run:
#   python -m vdgns.evaluate --run-id ID --checkpoint checkpoints/EXP/ID/last.ckpt \
#       --config docs/conf/encoding_probe.yaml --limit-test-batches 1
trainer:
  callbacks:
    - class_path: vdgns.evaluation.callbacks.EncodingProbe
      init_args: {k: 5, C: 1.0}
    - class_path: vdgns.evaluation.callbacks.Silhouette
      init_args: {lengths: [80]}
