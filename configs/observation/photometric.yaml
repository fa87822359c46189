# @package _global_
# What the fit compares with: colour alone, DIST's photometric warp to the nearest view
# (masks and depth ignored; needs colour frames). With observe.masks=given the masks still
# place the object (align.source=search) while the fit ignores them (w_sil 0).
# The code's rate a tenth of the silhouette fit's: each step's warp gradient (a few thousand
# pixels of four pairs) is noisy, and at 0.01 chair 10000 (pmo, true cameras) lost its legs and
# arms, which then give no pixels to bring them back (Chamfer x1000 9.19; at 0.001: 0.858, the
# Lin-style fit 0.902, docs/tables.md).
observe: {masks: none}
# The start: the mean code or whichever of 24 training codes has the lowest warp loss over the
# validation views (covering at least half the mean shape's pixels). From the mean code the
# warp alone settled on wrong cars (10008: 2.131, 10002: 2.297, a local minimum: its loss 0.022
# against 0.0095 from the right car); from the chosen code 0.155 and 0.146 (docs/tables.md).
optim: {w_sil: 0.0, w_depth: 0.0, w_photo: 1.0, lr_code: 0.001, start_candidates: 24}
