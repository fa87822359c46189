# The shipped demo (examples/demo): a short handheld video, small and fast.
defaults:
  - handheld
  - _self_

name: demo
trajectory:
  frames: 24
