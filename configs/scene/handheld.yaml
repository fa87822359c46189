# A handheld video: a textured object standing on a textured table top, a static photo
# panorama behind. Poses unknown (the pipeline runs COLMAP), intrinsics given (COLMAP on
# these CPUs needs a known focal length: pycolmap 4.2.1 crashed in poselib without one).
name: handheld
seed: 0
cameras: intrinsics
intrinsics: {width: 320, height: 240, fx: 280.0}
trajectory:
  kind: handheld
  frames: 40
  radius: 2.3
  elevation_deg: 32.0
  azimuth_start_deg: -70.0
  azimuth_arc_deg: 140.0
placement: {scale: 1.0, yaw_deg: 0.0, translation: [0.0, 0.0, 0.0], on_ground: true}
light: {direction: [0.5, 1.0, 0.4], ambient: 0.4, diffuse: 0.6}
effects: [color, shading, background, mask]
params:
  color: {mode: texture, texture: astronaut, tile: 0.8}
  background:
    far: panorama
    photos: [coffee, rocket, chelsea, hubble_deep_field, immunohistochemistry]
    plane: {height: 0.0, half_extent: 1.6, texture: gravel, tile: 3.2, tint: [0.85, 0.72, 0.55], shadow: 0.45}
