# A table prior for real furniture (tried, not shipped: docs/priors.md, session 35):
#   dist-train prior=table_real out=runs/table_real
# The table recipe at 6x192 (trained from scratch within 45 minutes on 2 cores, float32)
# with every real table mesh of both sources, each drawn 3 times an epoch and mirrored
# about its left-right plane, as chair_real does for chairs.
name: table_real
source:
  category: table
  procedural: true
  train_seeds: [0, 200]        # [start, stop): training shapes
  test_seeds: [10000, 10020]   # held out, for prior_eval
  meshes:
    - folder: ../shared/data/shapes/tables
      long_axis_x: true                      # tables have no front: long side along x
      validation: [Table1, Table11]
      repeat: 3
      mirror: true
    - folder: ../shared/data/shapes/ikea_tables   # IKEA's CAD tables (y up, not normalised)
      long_axis_x: true
      validation: [gladom, jokkmokk, tommaryd]
      repeat: 3
      mirror: true
decoder:
  code_size: 64
  dims: [192, 192, 192, 192, 192, 192]
  latent_in: [3]
  dropout_prob: 0.0
  weight_norm: true
samples:
  n: 30000                     # per shape (DeepSDF: 500,000)
  uniform_frac: 0.06
  seed: 0
  surface_resolution: 128
training:
  epochs: 500
  scenes_per_batch: 16
  samples_per_scene: 2048
  lr_decoder: 5.0e-4
  lr_codes: 1.0e-3
  lr_halve_every: 100
  clamp: 0.1
  code_reg: 1.0e-4
  code_reg_ramp: 25
  checkpoint_every: 25
  keep_snapshots: 1
  bf16: auto
  seed: 0
  threads: null
  max_minutes: 45              # the shipped budget on 2 cores
eval:
  n_test: 20
  n_train: 20
  iters: 800
  samples_per_iter: 8000
  samples: 100000
  resolution: 128
  chamfer_points: 30000
