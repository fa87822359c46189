# @package _global_
# What the fit compares with: the masks alone (the depth/ there is ignored).
observe: {masks: auto}
optim: {w_sil: 1.0, w_depth: 0.0, w_photo: 0.0}
