"""How the anatomy looks to a registration method: prostate contrast and orthogonal slice views."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy import ndimage

from .. import labels as L


def prostate_contrast(labels: np.ndarray, image: np.ndarray) -> dict:
    """Prostate mean HU against its one-voxel neighbour ring (6-connected), and the ring's make-up.

    ``fat_fraction``: share of the ring that is fat (any fat label, or HU < -30 on an imported image).
    """
    prost = labels == L.PROSTATE
    ring = ndimage.binary_dilation(prost) & ~prost
    if not prost.any() or not ring.any():
        return {}
    fat = np.isin(labels[ring], L.FAT_LABELS)
    kinds = {L.PELVIS_LABELS.get(int(k), str(k)): float((labels[ring] == k).mean()) for k in np.unique(labels[ring])}
    muscle = float(np.isin(labels[ring], L.MUSCLE_LABELS).mean())
    return {"prostate_mean_hu": float(image[prost].mean()), "neighbour_mean_hu": float(image[ring].mean()),
            "contrast_hu": float(image[prost].mean() - image[ring].mean()),
            "fat_fraction": float(fat.mean()), "muscle_fraction": muscle, "neighbours": kinds,
            "n_neighbour_voxels": int(ring.sum())}


def plot_slices(vol, path: str | Path, image: np.ndarray | None = None, title: str = "") -> Path:
    """Axial, coronal and sagittal slices through the prostate centre (CT window -160..240 HU and a
    bone window), with label contours, as one PNG."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img = vol.image if image is None else image
    lab = vol.labels
    prost = np.argwhere(lab == L.PROSTATE)
    kz, jy, ix = (prost.mean(axis=0).round().astype(int) if prost.size else np.array(lab.shape) // 2)
    sx, sy, sz = vol.grid.spacing
    views = [("axial", img[kz], lab[kz], (sx, sy)), ("coronal", img[:, jy, :][::-1], lab[:, jy, :][::-1], (sx, sz)),
             ("sagittal", img[:, :, ix][::-1], lab[:, :, ix][::-1], (sy, sz))]
    fig, axes = plt.subplots(2, 3, figsize=(15, 9.5))
    for col, (name, im, lb, (dx, dy)) in enumerate(views):
        ext = (0, im.shape[1] * dx, 0, im.shape[0] * dy)
        for row, (lo, hi) in enumerate(((-160.0, 240.0), (-400.0, 1400.0))):
            ax = axes[row, col]
            ax.imshow(im, cmap="gray", vmin=lo, vmax=hi, extent=ext, origin="upper", interpolation="nearest")
            if row == 1:
                for lid, c in ((L.PROSTATE, "r"), (L.BLADDER, "y"), (L.RECTUM, "c"), (L.LEVATOR_ANI, "m"),
                               (L.OBTURATOR_INTERNUS, "g")):
                    if (lb == lid).any():
                        ax.contour(lb == lid, levels=[0.5], colors=c, linewidths=0.7, extent=ext, origin="upper")
            ax.set_title(f"{name} (W {hi - lo:g} / L {(hi + lo) / 2:g})")
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(title or "synthetic pelvis: top soft-tissue window, bottom bone window with contours "
                 "(red prostate, yellow bladder, cyan rectum, magenta levator ani, green obturator int.)")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
