# A tiny setup that runs every stage in a few minutes (CI smoke test): 3 bodies, 4 short clips, few epochs.
name: quick
seed: 0
body: default
data:
  train_subjects: [[-1.0, -2.0], [1.0, 1.0]]
  test_subjects: [[0.0, -1.0]]
  validation_subjects: [[0.5, -1.5]]
  validation_motions: 1
  clips: ["09_01", "09_10", "02_01", "07_01"]
  held_out_motions: ["09_10"]
  max_frames: 60
  test_body_train_motions: 1
  test_body_new_motions: 1
  new_motion_subjects: 1
  batch: 4
  renders: 2
sim:
  model: membrane  # the surface model: the cheap engine for a smoke test
fit:
  noise_sequences: 1
ae:
  latent: 8
  sizes: [8]
  hidden: 32
  units: 1
  epochs: 3
  batch_size: 64
pose:
  latent: 10
  hidden: 64
  residual_units: 1
  mesh_pcs: 32
  epochs: 2
  stride: 16
  basis_poses: 500
regress:
  hidden: 32
  epochs: 3
  batch_size: 8
  window: 60
  warmup: 10
  stride: 30
  subject_epochs: 2
eval:
  paper_epochs: 3
  beta1: [-2.5, -1.0, 0.5]
  speed_sequences: 1
  speed_frames: 60
  render_clips: ["09_10"]
  render_frames: 2
  gif_frames: 10
  runtime_rounds: 3
  dyna_latent: 8
