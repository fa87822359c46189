# @package _global_
# What the fit compares with: the masks and DIST's photometric warp to the nearest view (needs
# colour frames). The warp at a tenth of the silhouette's weight: at 1 its code gradient was
# 4.3x the silhouette's (median of 8 steps at the aligned start, chair 10000, pmo) and the
# chair lost parts (Chamfer x1000 2.217); at 0.1 the silhouette keeps the outline while the
# warp keeps surface the masks cannot see, such as a backrest between its slats (0.663
# against 0.944 with the masks alone; docs/reconstruction.md, "The masks and the warp").
observe: {masks: auto}
optim: {w_sil: 1.0, w_depth: 0.0, w_photo: 0.1}
