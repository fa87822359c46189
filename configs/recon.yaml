# dist-recon VIDEO_DIR [overrides]: see `dist-recon --help`. Every key and its type: pipeline/config.py.
defaults:
  - recon_schema
  - prior: chair      # configs/prior/<name>.yaml; the shipped weights are models/<prior.name>
  - _self_

input: ???            # the VIDEO_DIR (given positionally)
workdir: ${hydra:runtime.output_dir}   # outputs/<input folder name> by default
prior_dir: null       # a prior folder in DeepSDF's layout; overrides prior=<name>
seed: 0
force: []             # stages to rerun even when done, e.g. force=[optimize,export]
only: null            # run this one stage (its inputs must exist), e.g. only=export

ingest:
  stride: 1
  max_frames: 40      # thinned evenly to at most this many
  max_side: 320       # longer image side after resizing
  blur_reject: true
  blur_ratio: 0.3     # drop frames whose sharpness is below this fraction of the median
poses:
  min_frames: 5
  exhaustive_max: 40  # exhaustive matching up to this many frames, sequential above
  overlap: 10         # sequential matching window
  focal_prior: 1.2    # focal = this * longer side when no intrinsics are given
  threads: 1          # COLMAP threads (extraction, matching, mapping); 1 with the seed: repeatable poses
observe:
  depth_keep: dense   # dense | "<p>%" | <points per frame>
align:
  headings: 16        # 22.5 degree steps, then
  refine_rounds: 3    # halvings of the step around the best (2.8 degrees)
  views: 8
  image_side: 64
  hull_resolution: 64
  tracer:
    preset: fast
optim:
  iters: 150
  views_per_step: 4
  rays_per_view: 2048 # pixels of the full frames per view and step; 0: whole images at image_side
  boundary_frac: 0.5  # of those, drawn from a band around the mask outline
  image_side: 64      # whole-image mode, the final IoU and the previews
  lr_code: 0.01
  lr_sim: 0.003       # chair 10000, true cameras: 0.001 left 0.016 of translation error (z), 0.003 0.005
  lr_final: 0.1       # cosine decay of both rates to this fraction at the last step
  code_warmup: 0      # steps over which the code's rate ramps up from 0 (docs/reconstruction.md: a wash on 10 chairs)
  w_sil: 1.0
  w_miss: 1.0         # weight of missed mask pixels against false hits in the silhouette loss
  w_depth: 1.0
  w_photo: 0.0        # photometric warp to the nearest view (colour L1); 0: off
  w_code: 0.01
  refine_cameras: false  # per-camera pose updates (COLMAP's noise); optim/cameras.json
  lr_cam: 1.0e-4
  w_cam: 1.0
  tracer:
    preset: fast
    gradient: implicit
  start_candidates: 0 # >0: start from the best of the mean code and this many training codes
  restarts: 0
  restart_iters: 10
  restart_sigma: 0.05
  ckpt_every: 10
  keep_best: true     # fall back to the best validated state when the last one's IoU on
  keep_best_margin: 0.02  # val_views is lower by more than this
  val_views: 8
  val_every: 30       # steps between those validations (8 whole views: ~1.3 steps' time each)
  preview_every: 50
export:
  resolution: 128
  overlays: 6
  tracer:
    preset: fast
evaluate:
  n_points: 30000

hydra:
  job:
    chdir: false
  run:
    dir: outputs/${basename:${input}}
  sweep:
    dir: outputs/${basename:${input}}-multirun
    subdir: ${hydra.job.override_dirname}
  output_subdir: .hydra
