prior:
  name: chair_real
  source:
    category: chair
    procedural: true
    train_seeds:
    - 0
    - 200
    test_seeds:
    - 10000
    - 10020
    meshes:
    - folder: ../shared/data/shapes/chairs
      rotate_y_deg: -90.0
      long_axis_x: false
      validation:
      - ChairArms4
      - ChairArms9
      - ChairNoArms3
      - ChairNoArms15
      repeat: 3
      mirror: true
      stretch: []
    - folder: ../shared/data/shapes/ikea_chairs
      rotate_y_deg: 0.0
      long_axis_x: false
      validation:
      - jokkmokk
      - leifarne
      - norraker
      - stefan
      - skogsta
      repeat: 3
      mirror: true
      stretch: []
  decoder:
    code_size: 64
    dims:
    - 192
    - 192
    - 192
    - 192
    - 192
    - 192
    latent_in:
    - 3
    dropout_prob: 0.0
    weight_norm: true
  samples:
    'n': 30000
    uniform_frac: 0.06
    seed: 0
    surface_resolution: 128
  training:
    epochs: 380
    scenes_per_batch: 16
    samples_per_scene: 2048
    lr_decoder: 0.0005
    lr_codes: 0.001
    lr_halve_every: 100
    clamp: 0.1
    code_reg: 0.0001
    code_reg_ramp: 25
    code_init_std: 1.0
    code_max_norm: 1.0
    checkpoint_every: 25
    keep_snapshots: 1
    bf16: auto
    seed: 0
    threads: 1
    max_minutes: 45.0
    init_from: null
  eval:
    n_test: 20
    n_train: 20
    iters: 800
    lr: 0.005
    samples_per_iter: 8000
    bf16: auto
    fp32_iters: 80
    code_init_std: 0.01
    code_reg: 0.0001
    samples: 100000
    resolution: 128
    chamfer_points: 30000
    grid: 8
out: models/chair_real
cache: ~/.cache/dist-recon/sdf_samples
resume: true
device: auto
