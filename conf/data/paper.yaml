# The paper's data sets (paper, Task & Datasets; the solver and renderer settings of the authors' taichi_elements runs).
# `make data` writes them under data/paper; any value can be overridden: `python -m data_gen --preset paper seed=1`.
name: paper
out: data/paper
seed: 0
n_frames: 400            # 4 s at 0.01 s per frame, every frame stored
materials: [water, snow, sand, elastic]
solver:                  # 2-D MLS-MPM (data_gen/mpm.py), taichi_elements constitutive models
  n_grid: 16             # dx = 1/16: about 50-300 particles per disc (mean ~120), see README
  padding: 1             # walls one cell from each side of the unit box
  E: 1.0e+6
  nu: 0.2
  density: 1000.0
  dt_factor: 0.02        # substep dt = 0.02 dx
  frame_dt: 0.01
  gravity: -9.8
  particles_per_cell: 4.0
  r_min: 0.1             # smallest disc radius (redraw the centre otherwise)
  wall_friction: 0.0     # Coulomb coefficient mu of the walls (0: frictionless slip walls)
video:
  stride: 5              # render every 5th frame: 20 fps, 80 frames over 4 s
  size: 64
  particle_radius_px: 2.0
  closing: 5
  backgrounds: null      # null: the 10 photos in data_gen/backgrounds; or a folder of your own images
splits:
  train: {per_material: 30, friction_angle: 45.0}
  val: {per_material: 6, friction_angle: 45.0}    # validation and checkpoint selection (own seeds)
  test: {per_material: 30, friction_angle: 45.0}
  sweep:                 # sand over friction angles, on a rough floor (docs/results.md, "Friction sweep"):
    {material: sand, angle_start: 0.0, angle_stop: 45.0, n_angles: 15, per_angle: 4,
     solver: {wall_friction: 1.0}}   # mu = tan 45 deg: the floor never slides before the sand yields
stats:                   # normalisation statistics written to metadata.json (training split only)
  first_frame: 100       # the first second is excluded from targets and evaluation
  history: 3             # C past velocities
  radius: 0.12           # connectivity radius R
  state_stride: 5        # every 5th state enters the edge statistics
chunk_size: 8            # trajectories per solver launch and per resumable part file
arch: cpu                # Taichi backend: cpu (bit-for-bit reproducible) or cuda
jobs: 2                  # worker processes (each runs Taichi single-threaded: bit-for-bit reproducible)
wait: false              # another generator writing the same folder: false = stop at once, true = wait for it
