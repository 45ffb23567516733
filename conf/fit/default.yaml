# `python -m vdgns.fit`: the paper's training set-up (Task & Datasets; Adam, lr 1e-4 x 0.95 per epoch, 50 epochs, as the authors trained). Every value can be
# overridden on the command line (`--trainer.max_epochs 5`, `--data.batch_size 16`, ...).
seed_everything: 0
trainer:
  max_epochs: 50              # the authors: 50 epochs
  accelerator: auto           # CPU here, a GPU when there is one
  devices: 1                  # `--trainer.devices 2 --trainer.strategy ddp` for DDP
  log_every_n_steps: 50
  logger: false               # vdgns.fit adds the MLflow logger (and keeps any logger given here)
  num_sanity_val_steps: 0
  enable_progress_bar: true
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:              # the best checkpoint by validation loss
        monitor: val/loss
        mode: min
        save_top_k: 1
        save_last: false
        filename: best-epoch{epoch}-step{step}
        auto_insert_metric_name: false
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:              # last.ckpt every 500 steps and at every epoch end (resume)
        every_n_train_steps: 500
        save_top_k: 0
        save_last: true
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: epoch
    # the paper's Results (vdgns.evaluation.callbacks), computed at the end of testing on rank 0 and logged
    # to MLflow under eval/* and evaluation/*; `every_n_epochs: n` also runs one during fit.
    # conf/fit/tiny.yaml repeats this whole list with cheap sizes (a list replaces, not merges)
    - class_path: vdgns.evaluation.callbacks.OneStepMSE        # Table 1
      init_args:
        state_stride: 1           # every test state ("averaged across the whole evaluation dataset")
    - class_path: vdgns.evaluation.callbacks.Rollout           # Figure 1 top-middle, GIFs
      init_args:
        start: null               # null = data.first_frame (t = 1 s)
        steps: 300                # to t = 4 s (cut to the 299 steps a 400-frame trajectory holds)
        max_trajectories: null    # every test trajectory
        frame_stride: 1           # W1 at every frame
        n_animations: 4           # one GIF per material
        gif_stride: 5             # real time at 20 fps
        escape: null              # as the paper: average every rollout, however far it drifts
        walls: true               # the solver's walls in the integrator (docs/results.md, Rollouts)
    - class_path: vdgns.evaluation.callbacks.NoiseRobustness   # Figure 1 top-left
      init_args:
        # levels: the paper's, vdgns.evaluation.studies.NOISE_LEVELS (fractions of the training noise)
        state_stride: 10
    - class_path: vdgns.evaluation.callbacks.LatentSpace       # Figure 1 top-right (VDGNS)
      init_args:
        quantile: 0.85
    - class_path: vdgns.evaluation.callbacks.Silhouette        # Figure 1 bottom-left (VDGNS)
      init_args: {}               # lengths: the paper's, vdgns.evaluation.studies.VIDEO_LENGTHS (frames)
    - class_path: vdgns.evaluation.callbacks.EncodingProbe     # P of unseen videos (VDGNS): classifiers
      init_args:                                    # fitted on train videos' P, scored on test's
        k: 5                      # neighbours of the k-NN vote
        C: 1.0                    # inverse L2 strength of the logistic regression on standardised P
    - class_path: vdgns.evaluation.callbacks.Linearity         # Figure 1 bottom-middle (VDGNS)
      init_args:
        n_interp: 10
        n_states: 16
    - class_path: vdgns.evaluation.callbacks.FrictionSweep     # Figure 1 bottom-right
      init_args:
        state_stride: 1
    - class_path: vdgns.evaluation.callbacks.Figure1           # the six panels in one figure
data:
  root: data/paper
  batch_size: 8               # states per batch and per device (the paper's 8)
  history: 3                  # C past velocities
  radius: null                # R: null = the data set's default_connectivity_radius (0.12)
  first_frame: 100            # the first second is excluded from validation, test, evaluation
  train_first_frame: null     # null = first_frame (the paper); 0 also trains on the fall and impacts
  video_frames: null          # null = the whole video (80 frames, 4 s at 20 fps)
  pairing: other              # a video of another trajectory of the same material
  noise:
    kind: gaussian            # the paper's; random_walk = DeepMind's; none
    edge_std: 0.05
    velocity_std: 0.002
    wall_std: 0.0
    correct_target: false     # the paper's clean targets; true: corrected for the velocity noise; [sand, snow]: those materials only
    velocity_scale: null      # per material, a factor on the velocity noise, e.g. {sand: 0.1, snow: 0.1}
    clean_fraction: 0.0       # share of training states without velocity noise (0: every state noisy, the paper)
  appearance:                 # how training videos look (vdgns/data/appearance.py)
    kind: random              # re-rendered at every draw: random colour, opacity, background; `stored`: the paper's
    mirror: true              # half of the draws mirrored left-right
    backgrounds: null         # null: the photographs the data set was rendered with; or a folder of your own
    held_out_backgrounds: 0   # the last n photographs are never drawn: only test videos show them
  val_split: val              # val/* and checkpoint selection on a split of its own, not on test
  val_state_stride: 10
  num_workers: 0
  verify: true                # check each file's sha256 against metadata.json (cached per file version)
mlflow:
  experiment: vdgns
