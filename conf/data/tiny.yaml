# A data set small enough for tests and the demo (seconds): the paper's pipeline, fewer trajectories.
base: paper
name: tiny
out: data/tiny
splits:
  train: {per_material: 3, friction_angle: 45.0}
  val: {per_material: 2, friction_angle: 45.0}    # 2: pairing "other" needs a second video
  test: {per_material: 2, friction_angle: 45.0}
  sweep: {material: sand, angle_start: 0.0, angle_stop: 45.0, n_angles: 3, per_angle: 1}
chunk_size: 4
