"""Pictures a person would rather look at than numbers: shaded meshes and a fit's curves."""
from __future__ import annotations

from pathlib import Path

import numpy as np

# Where shade() looks from (canonical frame: y up, the front towards +z).
FRONT_RIGHT, BACK_LEFT, SIDE = (1.6, 1.0, 2.2), (-1.6, 0.8, -2.2), (2.6, 0.4, 0.0)


def shade(verts: np.ndarray, faces: np.ndarray, size: int = 160, eye=FRONT_RIGHT) -> np.ndarray:
    """A grey Lambert image [size, size] in [0, 1] of a canonical mesh [V, 3], [F, 3] seen from
    the direction of ``eye`` at distance 2.6 (the unit sphere fills the view)."""
    import open3d as o3d
    import open3d.core as o3c

    img = np.ones((size, size))
    if len(faces) == 0:
        return img
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3c.Tensor(verts.astype(np.float32)), o3c.Tensor(faces.astype(np.uint32)))
    eye = np.asarray(eye, dtype=np.float64)
    rays = scene.create_rays_pinhole(fov_deg=45, center=[0, 0, 0], eye=(eye / np.linalg.norm(eye) * 2.6).tolist(),
                                     up=[0, 1, 0], width_px=size, height_px=size)
    ans = scene.cast_rays(rays)
    hit = np.isfinite(ans["t_hit"].numpy())
    light = np.array([0.4, 0.8, 0.5]) / np.linalg.norm([0.4, 0.8, 0.5])
    img = np.where(hit, 0.25 + 0.75 * np.abs(ans["primitive_normals"].numpy() @ light), 1.0)
    return img[::-1]  # Open3D's first image row is the bottom one


def fit_curves(rows: list[dict], path: Path) -> None:
    """Loss (log scale) and silhouette IoU per optimisation step (``optim/log.csv`` rows)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = [int(r["iter"]) for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(8, 2.8))
    axes[0].semilogy(it, [float(r["loss"]) for r in rows])
    axes[0].set(xlabel="step", ylabel="loss")
    iou = [(int(r["iter"]), float(r["iou"])) for r in rows if r.get("iou") not in (None, "", "nan")]
    val = [(int(r["iter"]), float(r["val_iou"])) for r in rows if r.get("val_iou") not in (None, "")]
    if iou:
        axes[1].plot(*zip(*iou), label="this step's rays", alpha=0.6)
    if val:
        axes[1].plot(*zip(*val), "o-", label="validation views")
    axes[1].set(xlabel="step", ylabel="silhouette IoU")
    if iou or val:
        axes[1].legend(fontsize=7)
    save_figure(fig, axes, path, dpi=100)


def save_figure(fig, axes, path: Path, dpi: int) -> None:
    """A matplotlib figure's last touches, the same for every plot of ours: a light grid on
    each of ``axes``, a tight layout, written to ``path`` and closed."""
    import matplotlib.pyplot as plt

    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def overview(workdir: Path, path: Path, frames: int = 3, height: int = 240) -> None:
    """A run's overlays (``frames`` of ``overlays/``, spread over them) beside a shaded view of
    its ``mesh_canonical.ply``, one row of ``height`` pixels: the README's demo picture,
    ``python -m pipeline.experiments.overview outputs/demo docs/images/demo.png``."""
    import cv2

    from .formats import read_mesh

    workdir = Path(workdir)
    shots = sorted((workdir / "overlays").glob("*.png"))
    if not shots:
        raise FileNotFoundError(f"{workdir / 'overlays'}: no overlays (run dist-recon on it first)")
    idx = np.unique(np.linspace(0, len(shots) - 1, frames).round().astype(int))
    tiles = []
    for i in idx:
        img = cv2.imread(str(shots[i]))
        img = cv2.resize(img, (round(img.shape[1] * height / img.shape[0]), height), interpolation=cv2.INTER_AREA)
        cv2.putText(img, f"frame {int(shots[i].stem)}", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
        tiles.append(img)
    mesh = (shade(*read_mesh(workdir / "mesh_canonical.ply"), size=height) * 255).astype(np.uint8)
    tiles.append(cv2.cvtColor(mesh, cv2.COLOR_GRAY2BGR))
    cv2.imwrite(str(path), np.concatenate(tiles, 1))

