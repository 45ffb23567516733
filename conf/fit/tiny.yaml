# preset tiny: `make data PRESET=tiny` data, a short run (tests and the demo).
trainer:
  max_epochs: 2
  limit_train_batches: 40
  limit_val_batches: 10
  limit_test_batches: 20        # the test loop; the callbacks below compute Table 1 on every 20th state
  log_every_n_steps: 5
  callbacks:   # replaces default.yaml's list: its first three entries are repeated verbatim
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val/loss
        mode: min
        save_top_k: 1
        save_last: false
        filename: best-epoch{epoch}-step{step}
        auto_insert_metric_name: false
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        every_n_train_steps: 500
        save_top_k: 0
        save_last: true
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: epoch
    # the evaluation callbacks, sized for seconds on a CPU
    - class_path: vdgns.evaluation.callbacks.OneStepMSE
      init_args:
        state_stride: 20
    - class_path: vdgns.evaluation.callbacks.Rollout
      init_args:
        start: null
        steps: 100                # to t = 2 s (a barely trained model piles particles up: slow)
        max_trajectories: 4       # one per material
        frame_stride: 10
        n_animations: 2
        gif_stride: 10
        walls: true
    - class_path: vdgns.evaluation.callbacks.NoiseRobustness
      init_args:
        # levels: the paper's, vdgns.evaluation.studies.NOISE_LEVELS (fractions of the training noise)
        state_stride: 60
    - class_path: vdgns.evaluation.callbacks.LatentSpace
      init_args:
        quantile: 0.85
        grid_size: 50
    - class_path: vdgns.evaluation.callbacks.Silhouette
      init_args: {}               # lengths: the paper's, vdgns.evaluation.studies.VIDEO_LENGTHS (frames)
    - class_path: vdgns.evaluation.callbacks.EncodingProbe
      init_args:
        k: 5
        C: 1.0
    - class_path: vdgns.evaluation.callbacks.Linearity
      init_args:
        n_interp: 5
        n_states: 2
    - class_path: vdgns.evaluation.callbacks.FrictionSweep
      init_args:
        state_stride: 30
    - class_path: vdgns.evaluation.callbacks.Figure1
data:
  root: data/tiny
  val_state_stride: 20
