# @package _global_
# What the fit compares with: colour alone, DIST's photometric warp to the nearest view
# (masks and depth ignored; needs colour frames). With observe.masks=given the masks still
# place the object (align.source=search) while the fit ignores them (w_sil 0).
observe: {masks: none}
optim: {w_sil: 0.0, w_depth: 0.0, w_photo: 1.0}
