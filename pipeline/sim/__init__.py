"""Scene simulator (``dist-sim``): VIDEO_DIRs with ground truth, rendered from meshes.

A scene (``configs/scene/*.yaml``) names a shape placement, a camera trajectory and an
ordered list of effects. The runner ray casts the object mesh once per view (Open3D) and
then calls only the effects the scene lists (``pipeline.sim.effects.REGISTRY``); a scene
that does not list an effect computes none of it and writes none of its files.

Output (the VIDEO_DIR layout of docs/conventions.md, read by ``dist-recon``)::

    images/000000.png ...   colour frames (only with an image effect; ``video`` writes
                            video.mp4 instead)
    masks/000000.png  ...   uint8, 255 = object (only with ``mask``)
    depth/000000.png  ...   uint16 z-depth in millimetres, 0 = missing (or .npy float
                            metres), only with ``depth``
    cameras.json            see below; absent when the scene hides its cameras
    meta.json               category, seed, effects that ran with their seconds, timings
    gt/mesh_canonical.ply   the shape in the canonical (prior) frame
    gt/sim3.json            {"scale", "R", "t"}: canonical -> world, x_w = s R x_c + t
    gt/cameras.json         the true cameras, same schema, always with poses

cameras.json schema (OpenCV/COLMAP convention, world-to-camera ``x_c = R x_w + t``;
pixel centres at +0.5)::

    {
      "width": 320, "height": 240,
      "K": [fx, fy, cx, cy],                 # shared intrinsics
      "frames": [                            # absent: intrinsics only, poses unknown
        {"name": "000000", "R": [[...], [...], [...]], "t": [tx, ty, tz]},
        {"name": "000001", "R": ..., "t": ..., "K": [fx, fy, cx, cy]},  # optional own K
        ...
      ]
    }

``name`` is the frame stem (for a video, the zero-based frame index). A frame's own "K"
overrides the shared one. ``scene.cameras``: ``given`` writes intrinsics and poses (noisy
ones under ``pose_noise``), ``intrinsics`` writes only width, height and K (the pipeline
must find poses, with a known pinhole camera), ``hidden`` writes no cameras.json at all.
"""
