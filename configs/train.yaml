# dist-train: DeepSDF prior training. Options of every key: pipeline/train.py (dataclasses).
#   dist-train prior=<chair|table|sofa|plane|car> out=<dir> [prior.training.epochs=N ...]
# Rerunning with the same out resumes from its latest checkpoint (resume=false: start over).
defaults:
  - train_schema
  - prior: chair
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_

out: ???
cache: ${oc.env:DIST_RECON_CACHE,'~/.cache/dist-recon'}/sdf_samples   # SDF sample files, keyed by shape and settings
resume: true

hydra:
  job:
    chdir: false
  run:
    dir: ${oc.select:out,.}   # nothing of Hydra's is written there (out/config.yaml has the config)
  output_subdir: null
