# @package _global_
# What the fit compares with: masks and depth (DIST's "Ours (mask)"; the default with both).
observe: {masks: auto}
optim: {w_sil: 1.0, w_depth: 1.0, w_photo: 0.0}
