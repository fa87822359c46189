# The pmo scene standing on a textured ground plane, for structure from motion. Plain pmo gives
# COLMAP too little: a 224 px object with fine brick texture over a panorama at infinity (no
# parallax) registered 4 of 40 frames (chair 10000), and 0 to 7 with the mapper's thresholds
# lowered or the features limited to the object. Same orbit, intrinsics, colour and photos.
defaults:
  - pmo
  - _self_

name: pmo_ground
placement: {on_ground: true}
params:
  background:
    far: panorama
    photos: [rocket, coffee, chelsea, astronaut, immunohistochemistry]
    plane: {height: 0.0, half_extent: 2.0, texture: gravel, tile: 3.2, tint: [0.85, 0.72, 0.55], shadow: 0.45}
