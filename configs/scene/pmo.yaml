# PMO-style synthetic sequences (Lin et al. 2019): 72 views, radius 2.5, elevations 15/30/45,
# azimuth steps of 15 degrees, f = 245 at 224x224, composited over a photo panorama.
name: pmo
seed: 0
cameras: given
intrinsics: {width: 224, height: 224, fx: 245.0}
trajectory:
  kind: orbit
  radius: 2.5
  elevations_deg: [15.0, 30.0, 45.0]
  azimuth_step_deg: 15.0
light: {direction: [0.4, 1.0, 0.6], ambient: 0.35, diffuse: 0.65}
effects: [color, shading, background, mask]
params:
  color: {mode: texture, texture: brick, tile: 0.6, tint: [1.35, 1.1, 0.9]}
  shading: {normals: smooth}
  background: {far: panorama, photos: [rocket, coffee, chelsea, astronaut, immunohistochemistry]}
