# dist-recon VIDEO_DIR [overrides]: see `dist-recon --help`. Every other key, with its type,
# default and meaning, is in pipeline/config.py (ReconConfig): the one place defaults live.
defaults:
  - recon_schema
  - prior: chair      # configs/prior/<name>.yaml; the shipped weights are models/<prior.name>
  - _self_

input: ???            # the VIDEO_DIR (given positionally)
workdir: ${hydra:runtime.output_dir}   # outputs/<input folder name> by default

hydra:
  job:
    chdir: false
  run:
    dir: outputs/${basename:${input}}
  sweep:
    dir: outputs/${basename:${input}}-multirun
    subdir: ${hydra.job.override_dirname}
  output_subdir: .hydra
