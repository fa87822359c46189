# dist-sim: render a scene preset (configs/scene/) of a shape into a VIDEO_DIR.
#   dist-sim scene=<preset> out=<dir> shape.mesh=<file>
#   dist-sim scene=<preset> out=<dir> shape.category=<name> shape.seed=<n>
# Options of every key: pipeline/sim/config.py (scene, shape), pipeline/sim/effects/*.py
# (scene.params.<effect>), pipeline/sim/trajectories.py (scene.trajectory).
defaults:
  - sim_schema
  - scene: pmo
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_

out: ???          # the VIDEO_DIR to write (required)

shape:
  mesh: null      # a mesh file; normalised to the canonical frame
  analytic: null  # a fixed analytic shape, e.g. armchair (the shipped demo's)
  category: chair # procedural category (pipeline/shapes/procedural.py) when mesh and analytic are null
  seed: 0
  resolution: 128 # marching-cubes grid for analytic and procedural shapes

hydra:
  job:
    chdir: false
  run:
    dir: ${oc.select:out,.}  # only created; nothing of Hydra's is written (meta.json has the config)
  output_subdir: null
