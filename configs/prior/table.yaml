# The shipped table prior: dist-train prior=table out=models/table
name: table
source:
  category: table
  procedural: true
  train_seeds: [0, 200]        # [start, stop): training shapes
  test_seeds: [10000, 10020]   # held out, for prior_eval
  meshes:
    - folder: ../shared/data/shapes/tables
      long_axis_x: true                      # tables have no front: long side along x
      validation: [Table1, Table11]
      repeat: 5                              # 6 real among 200 procedural: drawn 5x per epoch
decoder:                       # README: 6x256 against 6x192 and 8x256 on tables
  code_size: 64
  dims: [256, 256, 256, 256, 256, 256]
  latent_in: [3]
  dropout_prob: 0.0
  weight_norm: true
samples:
  n: 30000                     # per shape (DeepSDF: 500,000)
  uniform_frac: 0.06
  seed: 0
  surface_resolution: 128
training:
  epochs: 400                  # 6x256 fits 400 in ~32 min (6x192: 500 in ~30)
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
