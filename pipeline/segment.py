"""Object masks from posed frames alone: what the cameras orbit, found by plane-sweep stereo.

No model weights: the cameras and the frames are the evidence. The cameras look at the object,
so the point nearest their optical axes is its centre; COLMAP's sparse points (when there are
any) give its radius and the ground it stands on. Then, per view:

1. **Plane sweep.** Each neighbour view is warped onto this one through fronto-parallel planes
   at many depths (homographies, OpenCV) and compared by normalised cross-correlation in
   small windows; a pixel's best match inside the object's region (the ball around the centre,
   above the ground) is its object score, its best match anywhere else (nearer, farther, the
   ground, infinity) its background score. The two best neighbours count, so that a pixel
   occluded in one neighbour still matches in another.
2. **GrabCut** (OpenCV) from those scores: confident object / background pixels as hard
   labels, the rest as probable ones, everything whose ray misses the ball as background;
   specks apart from the main part dropped.
3. **Vote hull** (``hull_passes``): the views vote on voxels (a voxel is in the loose hull
   when ``hull_keep`` of the views that see it hold it, in the tight one at ``hull_sure``),
   and each view's GrabCut runs again with its stereo labels kept, background outside the
   loose hull's footprint, and the tight hull as the prior of a view that lost part of it.
   On 6 pmo_ground scenes (given cameras) the mean IoU went 0.877 -> 0.937, on 6 handheld
   ones it stayed 0.967. (A strict hull, every view agreeing, lowered it: 0.857 -> 0.845 on a
   pmo_ground chair, 0.935 -> 0.922 on a handheld one: the carve loses thin parts that most
   views hold. So did a second GrabCut that dropped the stereo's labels: the gaps between a
   backrest's slats, which few views of a handheld arc see through, filled in.)
4. **Contact gap** (``contact_slab``): where the hull ends above the ground, the pixels that
   see the gap between them are marked unsure rather than background (see ``contact_gap``).

Frames: the frames' own pixel convention (centres at +0.5, K = fx, fy, cx, cy).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .lens import cv_matrix


@dataclass
class SegmentConfig:
    neighbours: int = 4  # views warped onto each view
    best_of: int = 3  # of their scores, the mean of the best this many (occlusions, periodic texture)
    object_planes: int = 40  # depth hypotheses through the object's ball
    other_planes: int = 24  # nearer and farther ones, and infinity
    level_planes: int = 16  # planes level with the ground through the object's ball
    window: int = 7  # NCC window (pixels)
    min_texture: float = 4.0  # grey-level std below which a window decides nothing
    confident: float = 0.15  # score margin for a hard label
    grabcut_iters: int = 5
    hull_passes: int = 1  # rounds of the multi-view refinement (0: each view on its own)
    hull_keep: float = 0.6  # a voxel is in the loose hull when this share of the views that see it hold it
    hull_sure: float = 0.9  # and in the tight hull at this share
    hull_lost: float = 0.7  # a view whose mask holds less than this share of the tight hull lost part of the object
    contact_slab: float = 0.1  # a foot is what its part covers over this share of the hull's height above it (0: no gap)
    contact_grow: int = 1  # cells (voxels) the extended part is widened by on the ground
    contact_max: float = 0.5  # a longer gap, as a share of the hull's height: the object stands on something else


def nearest_point(o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """The point [3] nearest to all lines o + s d (o, d [N, 3], d unit), least squares."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for oi, di in zip(o, d):
        P = np.eye(3) - np.outer(di, di)
        A += P
        b += P @ oi
    return np.linalg.solve(A, b)


def look_at_point(R: np.ndarray, C: np.ndarray) -> np.ndarray:
    """The point [3] nearest every camera's optical axis (R [N, 3, 3] world-to-camera, C [N, 3])."""
    return nearest_point(C, R[:, 2, :])


def ground_plane(points: np.ndarray, up: np.ndarray, centre: np.ndarray, scale: float,
                 rng: np.random.Generator, tol: float = 0.01) -> tuple[np.ndarray, float] | None:
    """The dominant plane of the sparse points, (unit normal n pointing up, offset d: n.x = d)
    when it is roughly horizontal (within 30 degrees of ``up``), below the centre and holds
    a fifth of the points; else None. RANSAC, inliers within ``tol`` of ``scale``."""
    if len(points) < 50:
        return None
    if len(points) > 20000:
        points = points[rng.choice(len(points), 20000, replace=False)]
    tol, best, best_n = tol * scale, None, 0
    for _ in range(300):
        p = points[rng.choice(len(points), 3, replace=False)]
        n = np.cross(p[1] - p[0], p[2] - p[0])
        if np.linalg.norm(n) < 1e-12:
            continue
        n /= np.linalg.norm(n)
        if n @ up < 0:
            n = -n
        if n @ up < np.cos(np.radians(30)):
            continue
        inl = np.abs(points @ n - n @ p[0]) < tol
        if inl.sum() > best_n:
            best, best_n = (n, inl), int(inl.sum())
    if best is None or best_n < 0.2 * len(points):
        return None
    n, inl = best
    # Least squares on the inliers, keeping the orientation.
    q = points[inl]
    w, v = np.linalg.eigh(np.cov((q - q.mean(0)).T))
    n2 = v[:, 0] * np.sign(v[:, 0] @ n)
    d = float(n2 @ q.mean(0))
    if n2 @ centre <= d:
        return None
    return n2, d


def object_ball(points: np.ndarray | None, plane, centre: np.ndarray, dist: float) -> float:
    """The object's radius around ``centre``: the 95th percentile distance of the sparse
    points off the ground within half the camera distance, padded by 15%; 0.4 camera
    distances without points."""
    if points is None or len(points) < 20:
        return 0.4 * dist
    p = points
    if plane is not None:
        n, d = plane
        p = p[p @ n - d > 0.01 * dist]
    r = np.linalg.norm(p - centre, axis=1)
    r = r[r < 0.5 * dist]
    if len(r) < 10:
        return 0.4 * dist
    return float(np.clip(1.15 * np.percentile(r, 95), 0.1 * dist, 0.5 * dist))


def _ncc_parts(img: np.ndarray, w: int):
    mu = cv2.blur(img, (w, w))
    var = cv2.blur(img * img, (w, w)) - mu * mu
    return mu, np.maximum(var, 0)


def _ncc(a: np.ndarray, a_mu, a_var, b: np.ndarray, valid: np.ndarray, w: int, min_var: float) -> np.ndarray:
    b_mu, b_var = _ncc_parts(b, w)
    cov = cv2.blur(a * b, (w, w)) - a_mu * b_mu
    ok = (a_var > min_var) & (b_var > min_var) & valid
    return np.where(ok, cov / np.sqrt(a_var * b_var + 1e-6), -1.0)


def sweep_scores(i: int, grey: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, nbrs: list[int],
                 centre: np.ndarray, radius: float, plane, cfg: SegmentConfig,
                 points_out: list | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(object score, background score) [H, W] of view ``i``: the best NCC over depth planes
    whose point lies in the object's region, and over the others. ``points_out``: a list that
    gets the world points [M, 3] of the pixels matched best (NCC > 0.8) at a finite depth."""
    N, H, W = grey.shape
    Ki = cv_matrix(K[i])
    Ki_inv = np.linalg.inv(Ki)
    C = -R[i].T @ t[i]
    zc = float((R[i] @ centre + t[i])[2])
    near = max(zc - radius, 0.05 * zc)
    far = zc + radius
    inv = lambda a, b, n: 1.0 / np.linspace(1.0 / a, 1.0 / b, n)  # noqa: E731  (even in disparity)
    z_obj = inv(near, far, cfg.object_planes)
    n_near = cfg.other_planes // 4
    z_other = np.concatenate([inv(0.3 * near, near, n_near + 1)[:-1],
                              inv(far, 20 * far, cfg.other_planes - n_near)[1:], [np.inf]])
    # Each pixel's ray in the world, to place a hypothesis' point.
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    pix = np.stack([u, v, np.ones_like(u)], -1) @ Ki_inv.T  # camera ray at z = 1
    ray_w = pix @ R[i]  # world direction of z-depth 1 (R^T x, as rows)
    a = grey[i]
    w = cfg.window
    a_mu, a_var = _ncc_parts(a, w)
    min_var = cfg.min_texture ** 2
    obj = np.full((H, W), -1.0, np.float32)
    bg = np.full((H, W), -1.0, np.float32)
    ones = np.ones((H, W), np.float32)
    best = np.full((H, W), -1.0, np.float32)
    best_z = np.zeros((H, W))
    # Hypotheses (normal, offset, kind) of planes in camera i (n.X = d): fronto-parallel ones
    # at each depth, infinity, the ground itself at a few heights (a sweep of fronto-parallel
    # planes matches the slanted ground only roughly, and the object's region starts just
    # above it: without its own plane, ground pixels near the object won the object's score as
    # often as not), and planes level with the ground through the object's ball (table tops
    # and seats seen from above are slanted just as much).
    front = np.array([0, 0, 1.0])
    hyps = [(front, z, "sweep") for z in z_obj] + [(front, z, "far") for z in z_other]
    if plane is not None:
        n_i = R[i] @ plane[0]
        hyps += [(n_i, plane[1] + dz * radius + n_i @ t[i], "ground") for dz in (-0.01, 0.0, 0.01)]
        top = float(plane[0] @ centre - plane[1]) + radius
        hyps += [(n_i, plane[1] + h + n_i @ t[i], "level")
                 for h in np.linspace(0.03 * radius, top, cfg.level_planes) if h > 0]
    for n_h, z, kind in hyps:
        scores = []
        for j in nbrs:
            Rij = R[j] @ R[i].T
            tij = t[j] - Rij @ t[i]
            M = Rij if np.isinf(z) else Rij + np.outer(tij, n_h) / z
            Hm = cv_matrix(K[j]) @ M @ Ki_inv
            warped = cv2.warpPerspective(grey[j], Hm, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            valid = cv2.warpPerspective(ones, Hm, (W, H), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                        borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
            scores.append(_ncc(a, a_mu, a_var, warped, valid, w, min_var))
        s = np.sort(np.stack(scores), 0)[-cfg.best_of:].mean(0)
        inside = np.zeros((H, W), bool)  # infinity and the ground: background
        if kind in ("sweep", "level", "far") and np.isfinite(z):
            lam = z / (pix @ n_h)  # each pixel's z-depth on this plane
            X = C + lam[..., None] * ray_w
            inside = (lam > 0) & (np.linalg.norm(X - centre, axis=-1) < radius)
            if plane is not None:
                n, d = plane
                inside &= X @ n - d > 0.015 * radius
        obj = np.where(inside, np.maximum(obj, s), obj)
        bg = np.where(inside, bg, np.maximum(bg, s))
        if points_out is not None and kind != "ground" and np.isfinite(z):
            better = s > best
            best, best_z = np.where(better, s, best), np.where(better, z / (pix @ n_h), best_z)
    if points_out is not None:
        sel = best > 0.8
        points_out.append(C + best_z[sel][:, None] * ray_w[sel])  # z-depth times the z = 1 ray
    return obj, bg


def ball_footprint(K, R, t, centre: np.ndarray, radius: float, size: tuple[int, int]) -> np.ndarray:
    """Pixels [H, W] bool whose rays pass through the ball: the object can only be there."""
    H, W = size
    v, u = np.mgrid[0:H, 0:W].astype(np.float64) + 0.5
    fx, fy, cx, cy = K
    d = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1) @ R  # world directions
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    oc = centre - (-R.T @ t)
    along = d @ oc
    perp2 = (oc @ oc) - along ** 2
    return (perp2 < radius ** 2) & (along > 0)


def grabcut(img_bgr: np.ndarray, fg: np.ndarray, bg: np.ndarray, prob_fg: np.ndarray, allowed: np.ndarray,
            iters: int) -> np.ndarray:
    """GrabCut with hard labels ``fg`` / ``bg``, probable object ``prob_fg`` and nothing
    outside ``allowed``; the object mask [H, W] bool."""
    m = np.where(prob_fg, cv2.GC_PR_FGD, cv2.GC_PR_BGD).astype(np.uint8)
    m[bg | ~allowed] = cv2.GC_BGD
    m[fg & allowed] = cv2.GC_FGD
    if not (m == cv2.GC_FGD).any() and not (m == cv2.GC_PR_FGD).any():
        return np.zeros(m.shape, bool)
    bgd, fgd = np.zeros((1, 65)), np.zeros((1, 65))
    cv2.setRNGSeed(0)  # its GMMs start from k-means on OpenCV's global generator: same input, same mask
    try:
        cv2.grabCut(img_bgr, m, None, bgd, fgd, iters, cv2.GC_INIT_WITH_MASK)
    except cv2.error:  # one of the classes empty: keep the labels as they are
        pass
    return (m == cv2.GC_FGD) | (m == cv2.GC_PR_FGD)


def keep_main(mask: np.ndarray, seeds: np.ndarray | None = None, share: float = 0.1) -> np.ndarray:
    """The mask without specks: of its connected parts that hold a ``seeds`` pixel (all parts
    when none does), those of at least ``share`` of the largest one's area."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 2:
        return mask
    cand = np.arange(1, n)
    if seeds is not None:
        seeded = np.unique(lab[seeds & mask])
        if (seeded > 0).any():
            cand = seeded[seeded > 0]
    area = stats[cand, cv2.CC_STAT_AREA]
    return np.isin(lab, cand[area >= share * area.max()])


def pixels_of(X: np.ndarray, K, R, t, size: tuple[int, int]):
    """Where world points X [M, 3] fall in a camera K (fx, fy, cx, cy), R, t of ``size``
    (H, W): integer rows and columns [M] (the frames' convention: pixel k spans [k, k + 1);
    0 where not seen), whether each is in front and inside the frame [M] bool, and z-depth [M]."""
    H, W = size
    x = X @ R.T + t
    z = x[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = K[0] * x[:, 0] / z + K[2], K[1] * x[:, 1] / z + K[3]
    ok = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    return np.where(ok, v, 0).astype(int), np.where(ok, u, 0).astype(int), ok, z


def view_votes(X: np.ndarray, masks: np.ndarray, K, R, t, min_seen: int, whole: bool = False,
               hold: np.ndarray | None = None) -> np.ndarray:
    """The share [M] of the views that see each point X [M, 3] whose mask [N, H, W] holds it;
    0 where fewer than ``min_seen`` views see it (a point near the frames' edge that two views
    see and hold by chance is not evidence).

    A view sees the points in front of it inside its frame and, with ``whole``, when its mask
    holds something and keeps off the frame's border (the whole object is in the frame), every
    point: one outside its frame or behind it is then not the object. Without that, the space
    behind an object seen from one side (an arc of a handheld video) lies outside the frames of
    the views that would carve it: align's hull of a table grew to 2.9 times its width.
    ``hold`` [N, H, W] (e.g. the masks dilated) decides holding in place of ``masks``, which
    still decide whether a view sees the whole object.
    """
    held, seen = np.zeros(len(X), np.int32), np.zeros(len(X), np.int32)
    for i in range(len(masks)):
        m = masks[i].astype(bool)
        vi, ui, ok, _ = pixels_of(X, K[i], R[i], t[i], m.shape)
        # An empty mask says nothing of where the object is (a frame panned away from it).
        inside = m.any() and not (m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any())
        seen += 1 if whole and inside else ok
        held += ok & (m if hold is None else hold[i].astype(bool))[vi, ui]
    return np.where(seen >= min_seen, held / np.maximum(seen, 1), 0.0)


def _grid(lo: np.ndarray, hi: np.ndarray, step: float) -> np.ndarray:
    """Cell centres [M, 3] of a grid of ``step`` covering the box lo..hi."""
    n = np.maximum(np.ceil((hi - lo) / step).astype(int), 1)
    axes = [lo[k] + (np.arange(n[k]) + 0.5) * step for k in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def vote_hull(masks: np.ndarray, K, R, t, centre: np.ndarray, radius: float, plane,
              keep: float) -> tuple[np.ndarray, np.ndarray, float]:
    """A visual hull by vote: voxel centres [M, 3] above the ground, the share [M] of the
    views seeing each that hold it in their mask (``masks`` [N, H, W]), and the voxel size.

    A strict hull (every view must agree) loses every thin part that one view misses; a vote
    keeps what most views hold and drops what only a few do (a patch of background in one
    view lies in no other view's mask). A coarse pass over the object's ball finds the box
    of the voxels at ``keep``; the fine pass fills it with voxels about a pixel across at the
    object's distance, so that the hull projects back without holes."""
    def above(X):
        return X if plane is None else X[X @ plane[0] - plane[1] > 0]

    min_seen = max(3, len(masks) // 2)
    coarse_step = 2 * radius / 48
    coarse = above(_grid(centre - radius, centre + radius, coarse_step))
    coarse = coarse[np.linalg.norm(coarse - centre, axis=1) < radius]
    held = coarse[view_votes(coarse, masks, K, R, t, min_seen) >= keep]
    if not len(held):
        return np.zeros((0, 3)), np.zeros(0), 1.0
    lo, hi = held.min(0) - coarse_step, held.max(0) + coarse_step
    C = -np.einsum("nji,nj->ni", R, t)
    step = float(np.median(np.linalg.norm(C - centre, axis=1)) / np.median(K[:, 0]))  # one pixel there
    step = max(step, float(np.prod(hi - lo) / 4e6) ** (1 / 3))  # at most ~4M voxels
    fine = above(_grid(lo, hi, step))
    return fine, view_votes(fine, masks, K, R, t, min_seen), step


def hull_footprint(X: np.ndarray, K, R, t, size: tuple[int, int], step: float) -> np.ndarray:
    """Pixels [H, W] bool covered by voxels X [M, 3] of size ``step``: their centres splatted,
    then closed over the voxel's footprint at their median depth."""
    out = np.zeros(size, np.uint8)
    vi, ui, ok, z = pixels_of(X, K, R, t, size)
    if not ok.any():
        return out > 0
    out[vi[ok], ui[ok]] = 1
    k = 2 * max(1, int(np.ceil(K[0] * step / np.median(z[ok])))) + 1
    return cv2.morphologyEx(out, cv2.MORPH_CLOSE, np.ones((k, k), np.uint8)) > 0


def refine_masks(frames: np.ndarray, masks: np.ndarray, hard: np.ndarray, K, R, t, centre: np.ndarray,
                 radius: float, plane, cfg: SegmentConfig) -> np.ndarray:
    """Each view's mask [N, H, W] redone with what the other views say: GrabCut again, the
    stereo's own hard labels ``hard`` [N, 2, H, W] (object, background) kept, everything
    outside the loose vote hull's footprint now background too (the patches of background
    one view took), the view's own mask inside it probable object, and the tight hull sure
    object where the view agrees. A view that lost a good part of the tight hull (a leg
    against the gravel, a table top seen edge-on) gets the tight hull as probable object."""
    X, share, step = vote_hull(masks, K, R, t, centre, radius, plane, cfg.hull_keep)
    if not len(X):
        return masks
    size = masks.shape[1:]
    grow = np.ones((5, 5), np.uint8)
    X_loose, X_tight = X[share >= cfg.hull_keep], X[share >= cfg.hull_sure]
    out = []
    for i, m in enumerate(masks):
        loose = hull_footprint(X_loose, K[i], R[i], t[i], size, step)
        tight = hull_footprint(X_tight, K[i], R[i], t[i], size, step)
        fg = hard[i, 0] | (cv2.erode((m & tight).astype(np.uint8), grow) > 0)
        prob = m & loose
        if (m & tight).sum() < cfg.hull_lost * tight.sum():
            prob |= tight
        allowed = cv2.dilate(loose.astype(np.uint8), grow) > 0
        out.append(keep_main(grabcut(frames[i], fg, hard[i, 1], prob, allowed, cfg.grabcut_iters), fg))
    return np.stack(out)


def _feet(occ: np.ndarray, step: float, top: float, cfg: SegmentConfig) -> list[tuple[float, np.ndarray]]:
    """Where the hull's parts begin above the ground: (height, cells [A, B] bool) of each part.

    ``occ`` [L, A, B] is the hull on a grid of ``step`` in the ground's frame, level 0 on the
    ground. Going up level by level, a connected part of a level that lies over nothing of the
    levels below starts a foot (a leg's end, the bottom of a ball; four cells at least, and
    parts a cell apart count as one: a level's voxels are a noisy slice); the foot's cells are
    what its part covers over the next ``contact_slab`` of the height above it, up to where it
    joins a part four times its size (a leg's slab took in the seat the leg holds up, and the
    whole space under the seat turned unsure: 9.4% of the pixels of pmo_ground chair 10000,
    against 1.8% under the hull's lowest part alone). Feet on the ground
    (within two levels of it) and those higher than ``contact_max`` of the rest of the hull's
    height (a stand the masks rightly left out) are not returned."""
    below = np.zeros(occ.shape[1:], np.uint8)  # the footprint of every level so far
    one, reach = np.ones((3, 3), np.uint8), np.ones((5, 5), np.uint8)
    feet: list[list] = []  # [start level, last level of its slab, cells]
    for k in range(len(occ)):
        lvl = occ[k].astype(np.uint8)
        if not lvl.any():
            continue
        n, lab = cv2.connectedComponents(cv2.dilate(lvl, one), connectivity=8)
        under = cv2.dilate(below, one) > 0
        for c in range(1, n):
            part = (lab == c) & (lvl > 0)
            for f in feet:
                if k > f[1] or not (part & (cv2.dilate(f[2].astype(np.uint8), one) > 0)).any():
                    continue
                if part.sum() > 4 * f[2].sum():  # the leg reached the seat: the foot ends below
                    f[1] = k - 1
                else:  # a leg slants by two cells a level at most (63 degrees)
                    f[2] |= part & (cv2.dilate(f[2].astype(np.uint8), reach) > 0)
            if part.sum() >= 4 and not (part & under).any():
                slab = int(cfg.contact_slab * (top / step - k))
                feet.append([k, k + slab, part.copy()])
        below |= lvl
    return [(k * step, cells) for k, _, cells in feet
            if k >= 2 and k * step <= cfg.contact_max * (top - k * step)]


def contact_gap(masks: np.ndarray, K, R, t, centre: np.ndarray, radius: float, plane,
                cfg: SegmentConfig, hull: tuple | None = None) -> np.ndarray:
    """Pixels [N, H, W] bool that a mask calls background where the object may stand: rays
    through the gap between a foot of the vote hull and the ground below it.

    The object rests on the ground, yet near the contact its foot and the ground lie at one
    depth, so the stereo cannot tell them apart, and a dark leg in its own shadow is the
    gravel's colour too: the masks of most views then lose the lower legs together, and no
    vote across views brings them back (pmo_ground chair 10000: the hull ended 20% above
    the ground). Those pixels are neither object nor background: the fit leaves them to the
    prior instead of carving the legs away. Each foot of the hull (``_feet``: where a part
    begins over nothing below it) is projected onto the ground (``contact_grow`` cells wider)
    and extruded from the ground to it. Every leg is its own foot: the legs are lost at
    different heights (pmo_ground chair 10001: the lowest at 9% of the hull's height, others
    at a quarter), and a gap taken under the hull's lowest part alone covered one leg's end;
    nor is that lowest part a foot of its own beside them (it spans the stretchers between
    the legs, and the column under a stretcher is background from every side).
    Only a foot's cells under the tight hull (``hull_sure``) count: a leg lost near the
    ground ends under what every view holds, while a part of the loose hull alone, beside the
    object, is where some views' masks strayed (handheld table 10002). None without a ground
    plane or where the hull reaches the ground somewhere: the parts of a vote hull under a
    table top or a car are partly phantoms (where the cones of the views that see past
    different legs cross), and each became a foot, its column background seen
    from every side (handheld table 10001: 0.7% of the pixels unsure, 0.5% of them object).
    (pmo_ground chair 10000 with COLMAP's poses: a gap of 16% of the hull's height.)
    ``hull``: ``vote_hull`` of these masks, where the caller has it."""
    N, H, W = masks.shape
    none = np.zeros(masks.shape, bool)
    if plane is None:
        return none
    X, share, step = hull or vote_hull(masks, K, R, t, centre, radius, plane, cfg.hull_keep)
    X, sure = X[share >= cfg.hull_keep], X[share >= cfg.hull_sure]
    if not len(X):
        return none
    n, d = plane
    e1 = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    h = X @ n - d  # heights above the ground
    cell = lambda P: np.round(np.stack([P @ e1, P @ e2], 1) / step).astype(int)  # noqa: E731  (on the ground's grid)
    ij = cell(X)
    lo = ij.min(0) - cfg.contact_grow - 1
    ij -= lo
    k = np.maximum(np.floor(h / step).astype(int), 0)
    occ = np.zeros((k.max() + 1, *(ij.max(0) + cfg.contact_grow + 2)), bool)
    occ[k, ij[:, 0], ij[:, 1]] = True
    g = 2 * cfg.contact_grow + 1
    top, kb = float(h.max()), int(k.min())
    if kb < 2:  # the hull stands on the ground: the parts that start higher are phantoms, if any
        return none
    # Each foot stops where it meets a part four times its size; the hull's lowest tenth as a
    # whole has no such bound, and took in what lies between the legs there (pmo_ground chair
    # 10003: a stretcher and the phantom between the legs beside it, 2890 cells against 57-122
    # a leg; 5.2% of the pixels unsure, 19% of them object, and the fit laid a bar on the
    # ground under the stretcher: Chamfer x1000 0.673 against 0.453 from the feet alone).
    feet = _feet(occ, step, top, cfg)
    # A lost leg ends under what every view holds (the tight hull stands over each of its
    # cells); a part of the loose hull alone, off to the side, is where some views' masks
    # strayed: its column was a phantom (handheld table 10002: a 970-cell foot beside the
    # table, nothing tight above any cell of it; align's carve grew into it, scale 1.58 against
    # 1.10 from the true masks, and the fit failed, Chamfer x1000 238).
    ab = cell(sure) - lo
    ab = ab[(ab >= 0).all(1) & (ab < occ.shape[1:]).all(1)]
    under_sure = np.zeros(occ.shape[1:], bool)
    under_sure[ab[:, 0], ab[:, 1]] = True
    under_sure = cv2.dilate(under_sure.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0  # a level is a noisy slice
    feet = [(height, cells & under_sure) for height, cells in feet if (cells & under_sure).any()]
    gap = []
    for height, cells in feet:
        cells = cv2.dilate(cells.astype(np.uint8), np.ones((g, g), np.uint8)) > 0
        a, b = np.nonzero(cells)
        ground = ((a + lo[0])[:, None] * e1 + (b + lo[1])[:, None] * e2) * step + d * n  # [C, 3] on the plane
        levels = np.arange(0.0, height + step, step)
        gap.append((ground[:, None] + levels[None, :, None] * n).reshape(-1, 3))
    if not gap:
        return none
    gap = np.concatenate(gap)
    return np.stack([hull_footprint(gap, K[i], R[i], t[i], (H, W), step) for i in range(N)]) & ~masks


def hull_agreement(masks: np.ndarray, K, R, t, X: np.ndarray, step: float) -> float:
    """The mean over views of the IoU between a view's mask [N, H, W] and the footprint of the
    hull voxels X [M, 3] (of size ``step``) in it: how much of the shape the silhouettes pin
    down. Near 1 only when the hull the masks span is close to each of them, which holds for a
    closed, convex-ish object (a car: 0.77 to 0.81 with the loose vote hull); thin parts,
    holes and concavities leave a hull that is larger than what any view holds (chairs and
    tables: 0.62 to 0.68)."""
    if not len(X):
        return 0.0
    iou = []
    for i, m in enumerate(masks):
        f = hull_footprint(X, K[i], R[i], t[i], m.shape, step)
        iou.append((f & m).sum() / max((f | m).sum(), 1))
    return float(np.mean(iou))


def estimate_masks(frames: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, points: np.ndarray | None,
                   up: np.ndarray, cfg: SegmentConfig = SegmentConfig(), progress=None
                   ) -> tuple[np.ndarray, np.ndarray, dict]:
    """Object masks [N, H, W] bool of ``frames`` [N, H, W, 3] uint8 BGR seen by cameras K [N, 4],
    R [N, 3, 3], t [N, 3] (world-to-camera), with COLMAP's sparse ``points`` [P, 3] (or None)
    and the world ``up`` [3]; the pixels [N, H, W] bool whose label is unsure (``contact_gap``);
    and what was found (centre, radius, plane, per-step figures)."""
    N, H, W = frames.shape[:3]
    C = -np.einsum("nji,nj->ni", R, t)
    centre = look_at_point(R, C)
    dist = float(np.linalg.norm(C - centre, axis=1).mean())
    rng = np.random.default_rng(0)
    grey = np.stack([cv2.cvtColor(f, cv2.COLOR_BGR2GRAY).astype(np.float32) for f in frames])
    D = np.linalg.norm(C[:, None] - C[None], axis=-1) + np.eye(N) * 1e9
    nbrs_of = lambda i: [int(j) for j in np.argsort(D[i])[:cfg.neighbours]]  # noqa: E731
    stereo = points is None or len(points) < 50
    if stereo:  # no SfM points (cameras given): the best-matched pixels of a few views instead
        found = []
        for i in np.linspace(0, N - 1, min(N, 4)).round().astype(int):
            sweep_scores(int(i), grey, K, R, t, nbrs_of(i), centre, 0.4 * dist, None, cfg, found)
        points = np.concatenate(found) if found else None
    # Stereo points sit on the sweep's depth steps (about 2% of the distance apart).
    plane = ground_plane(points, up, centre, dist, rng, 0.02 if stereo else 0.01) if points is not None else None
    radius = object_ball(points, plane, centre, dist)
    masks, hard = [], []
    # A window straddling the outline matches at the object's depth on both sides of it:
    # hard object labels are pulled in by half a window.
    shrink = np.ones((cfg.window, cfg.window), np.uint8)
    for i in range(N):
        obj, bg = sweep_scores(i, grey, K, R, t, nbrs_of(i), centre, radius, plane, cfg)
        allowed = ball_footprint(K[i], R[i], t[i], centre, radius, (H, W))
        sure = (obj > bg + cfg.confident) & (obj > 0.5) & allowed
        fg_hard = cv2.erode(sure.astype(np.uint8), shrink) > 0
        bg_hard = (bg > obj + cfg.confident) & (bg > 0.5)
        m = grabcut(frames[i], fg_hard, bg_hard, (obj > bg + 0.05) & (obj > 0.3), allowed, cfg.grabcut_iters)
        # The object is the part the stereo is sure of, not a patch of background GrabCut
        # liked better (a table seen edge-on: its thin top gave few sure pixels).
        masks.append(keep_main(m, sure))
        hard.append((fg_hard, bg_hard))
        if progress:
            progress(i + 1, N)
    masks, hard = np.stack(masks), np.array(hard)
    for _ in range(cfg.hull_passes):
        masks = refine_masks(frames, masks, hard, K, R, t, centre, radius, plane, cfg)
    hull = vote_hull(masks, K, R, t, centre, radius, plane, cfg.hull_keep)
    unsure = contact_gap(masks, K, R, t, centre, radius, plane, cfg, hull) if cfg.contact_slab > 0 \
        else np.zeros_like(masks)
    X, share, step = hull
    agreement = hull_agreement(masks, K, R, t, X[share >= cfg.hull_keep], step)
    info = {"centre": centre.tolist(), "radius": radius, "camera_distance": dist,
            "ground_plane": None if plane is None else {"normal": plane[0].tolist(), "offset": plane[1]},
            "object_fraction": float(masks.mean()), "unsure_fraction": float(unsure.mean()),
            "hull_agreement": agreement,
            "points_from": "stereo" if stereo else "sfm"}
    return masks, unsure, info
