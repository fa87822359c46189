# A chair prior for real furniture: dist-train prior=chair_real out=models/chair_real
# The shipped chair prior's recipe with every real chair mesh of both sources (the old CAD
# chairs and IKEA's), each drawn 3 times an epoch and mirrored about its left-right plane
# (a mirrored copy is a training shape of its own). Measured against `chair` in
# docs/priors.md ("A prior for real chairs: mirrored real meshes, from scratch").
name: chair_real
source:
  category: chair
  procedural: true
  train_seeds: [0, 200]        # [start, stop): training shapes
  test_seeds: [10000, 10020]   # held out, for prior_eval
  meshes:
    - folder: ../shared/data/shapes/chairs   # open CAD chairs (../shared/data/README.md)
      rotate_y_deg: -90                      # their backrests face -x; ours face -z
      repeat: 3
      mirror: true
      validation: [ChairArms4, ChairArms9, ChairNoArms3, ChairNoArms15]
    - folder: ../shared/data/shapes/ikea_chairs   # IKEA's CAD chairs, backrests already at -z
      repeat: 3
      mirror: true
      validation: [jokkmokk, leifarne, norraker, stefan, skogsta]
decoder:
  code_size: 64
  dims: [192, 192, 192, 192, 192, 192]
  latent_in: [3]
  dropout_prob: 0.0
  weight_norm: true
samples:
  n: 30000
  uniform_frac: 0.06
  seed: 0
  surface_resolution: 128
training:
  epochs: 380                  # what 45 minutes bought on a 2-core AVX2 CPU (float32), one thread beside another run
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
  max_minutes: 45
eval:
  n_test: 20
  n_train: 20
  iters: 800
  samples_per_iter: 8000
  samples: 100000
  resolution: 128
  chamfer_points: 30000
