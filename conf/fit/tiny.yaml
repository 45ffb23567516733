# preset tiny: `make data PRESET=tiny` data, a short run (tests and the demo).
trainer:
  max_epochs: 2
  limit_train_batches: 40
  limit_val_batches: 10
  log_every_n_steps: 5
data:
  root: data/tiny
  val_state_stride: 20
