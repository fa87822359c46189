# @package _global_
# What the fit compares with: the masks and DIST's photometric warp to the nearest view (needs
# colour frames), the depth/ there ignored. The default does the same on colour frames with
# masks and no depth (optim.w_photo: null, pipeline/stages/optimize.py, photo_weight). The warp
# at 0.03 of the silhouette's weight: at 1 its code gradient was 4.3x the silhouette's (chair
# 10000, pmo) and the chair lost parts (Chamfer x1000 2.217); at 0.1 the warp kept a backrest
# between its slats but removed the lower legs of three of the quality table's ten chairs over
# gravel (median 0.553 -> 0.842); at 0.03 it keeps both (docs/reconstruction.md, "The warp by
# default"). The default gives 0.1 beside estimated masks (0.03 where they agree with their
# hull: segment.hull_agreement); this mode 0.03 beside either.
observe: {masks: auto}
optim: {w_sil: 1.0, w_depth: 0.0, w_photo: 0.03}
