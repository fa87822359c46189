# DIST's sparse-depth setting: one view with depth (dense, a percentage, or N points) and a
# mask; no colour is rendered. Sparsity: scene.params.depth_sparsity.keep=dense|50%|10%|100|50|20
name: sparse_depth
seed: 0
cameras: given
intrinsics: {width: 320, height: 240, fx: 300.0}
trajectory: {kind: single, radius: 2.0, elevation_deg: 20.0, azimuth_deg: 30.0}
effects: [mask, depth, depth_sparsity]
params:
  depth: {format: png}
  depth_sparsity: {keep: 100}
