"""Figures of a case as the paper shows them (Fig. 2, Fig. 3): orthogonal slices with organ contours.

:func:`error_magnitude` is the scorer's ε map itself (``solver.fields.composition_residual``
with the arguments :func:`solver.scoring.score_field` uses), so a figure shows what was scored.

Arrays follow DESIGN.md: scalar volumes ``(Z, Y, X)``. Slices go through the prostate's centroid
(the volume centre when there is none). Pixels keep their physical aspect ratio (``grid.spacing``).
Matplotlib's Agg backend writes PNG; nothing here needs a display.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .grid import Grid

CONTOUR_ORGANS = ("prostate", "bladder", "rectum", "bone")
COLOURS = {"prostate": "#e41a1c", "bladder": "#377eb8", "rectum": "#4daf4a", "bone": "#ffff33"}
VIEWS = ("axial", "coronal", "sagittal")
NOT_SCORED = "#c8c8c8"  # NaN pixels of a panel (outside the validity mask)


@dataclass
class Panel:
    """One row of the figure: a volume (Z, Y, X), its display range and the labels whose contours it gets."""
    title: str
    volume: np.ndarray
    vmin: float
    vmax: float
    cmap: str = "gray"
    labels: np.ndarray | None = None
    colorbar: str | None = None


def slice_centre(labels: np.ndarray, labels_table: dict[int, str], organ: str = "prostate") -> tuple[int, int, int]:
    """(z, y, x) voxel index of the organ's centroid, or of the volume centre when the organ is absent."""
    ids = [k for k, v in labels_table.items() if v == organ]
    idx = np.argwhere(np.isin(labels, ids)) if ids else np.empty((0, 3))
    if len(idx) == 0:
        return tuple(int(s) // 2 for s in labels.shape)
    return tuple(int(round(c)) for c in idx.mean(axis=0))


def _cut(vol: np.ndarray, view: str, c: tuple[int, int, int]) -> np.ndarray:
    z, y, x = c
    if view == "axial":
        return vol[z]            # (Y, X)
    if view == "coronal":
        return vol[:, y, :]      # (Z, X)
    return vol[:, :, x]          # (Z, Y)


def _extent(grid: Grid, view: str) -> list[float]:
    sx, sy, sz = grid.spacing
    nx, ny, nz = grid.size
    w, h = {"axial": (nx * sx, ny * sy), "coronal": (nx * sx, nz * sz), "sagittal": (ny * sy, nz * sz)}[view]
    return [0.0, w, 0.0, h]


def render_panels(panels: list[Panel], grid: Grid, labels_table: dict[int, str], centre: tuple[int, int, int],
                  out: str | Path, title: str = "") -> Path:
    """Write a PNG with one row per panel and one column per view (axial, coronal, sagittal)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    out = Path(out)
    fig, axes = plt.subplots(len(panels), 3, figsize=(11, 3.4 * len(panels)), squeeze=False)
    ids = {name: [k for k, v in labels_table.items() if v == name] for name in CONTOUR_ORGANS}
    for row, panel in zip(axes, panels):
        for ax, view in zip(row, VIEWS):
            # axial: anterior (low y in LPS) up; coronal/sagittal: superior (high z) up
            origin = "upper" if view == "axial" else "lower"
            cmap = matplotlib.colormaps[panel.cmap].with_extremes(bad=NOT_SCORED)  # NaN: outside the scored domain
            im = ax.imshow(_cut(panel.volume, view, centre), cmap=cmap, vmin=panel.vmin, vmax=panel.vmax,
                           extent=_extent(grid, view), origin=origin, interpolation="nearest")
            if panel.labels is not None:
                lab = _cut(panel.labels, view, centre)
                h, w = lab.shape
                e = _extent(grid, view)
                xs = np.linspace(e[0], e[1], w)
                ys = np.linspace(e[3], e[2], h) if origin == "upper" else np.linspace(e[2], e[3], h)
                for name, organ_ids in ids.items():
                    mask = np.isin(lab, organ_ids)
                    if organ_ids and mask.any() and not mask.all():
                        ax.contour(xs, ys, mask.astype(float), levels=[0.5], colors=COLOURS[name], linewidths=1.0)
            ax.set_title(f"{panel.title}: {view}", fontsize=9)
            ax.set_xticks([])
            ax.set_yticks([])
        if panel.colorbar:
            fig.colorbar(im, ax=row.tolist(), shrink=0.8, label=panel.colorbar)
    handles = [Line2D([], [], color=COLOURS[n], label=n) for n in CONTOUR_ORGANS if ids[n]]
    if handles:
        fig.legend(handles=handles, loc="lower center", ncol=len(handles), frameon=False)
    if title:
        fig.suptitle(title)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name("." + out.name + ".tmp.png")
    fig.savefig(tmp, dpi=80)
    plt.close(fig)
    tmp.replace(out)
    return out


def error_magnitude(forward: np.ndarray, inverse: np.ndarray, grid: Grid, field: np.ndarray,
                    convention: str = "inverse") -> np.ndarray:
    """|ε| (Z, Y, X) in mm at reference-grid voxels, as scored: |u(x) + ŵ(x + u(x))| (inverse) or
    |v̂(x) + w(x + v̂(x))| (forward); ``field`` canonical (Z, Y, X, 3), mm, LPS, on ``grid``."""
    from .fields import composition_residual, norm
    from .scoring import CONVENTIONS

    if convention not in CONVENTIONS:
        raise ValueError(f"convention must be one of {CONVENTIONS}, got {convention!r}")
    u = np.asarray(forward, np.float64)
    f = np.asarray(field, np.float64)
    resid = composition_residual(u, grid, f, grid) if convention == "inverse" else \
        composition_residual(f, grid, inverse, grid)  # as score_field passes it (float32 from the bundle)
    return norm(resid)


def error_panel(error_mm: np.ndarray, valid: np.ndarray, reference_labels: np.ndarray, title: str) -> Panel:
    """The Fig. 3 row: |ε| (Z, Y, X) in mm inside the validity mask (NaN, not drawn, elsewhere), scaled to
    its 99th percentile there, with the reference labels' contours."""
    shown = np.where(valid, error_mm, np.nan)
    top = float(np.nanpercentile(shown, 99)) if np.isfinite(shown).any() else 1.0
    return Panel(title, shown, 0.0, top if top > 0 else 1.0, cmap="inferno", labels=reference_labels,
                 colorbar="|ε_abs| [mm]")


def case_panels(reference_image: np.ndarray, deformed_image: np.ndarray, reference_labels: np.ndarray,
                deformed_labels: np.ndarray | None, displacement_mm: np.ndarray | None,
                error_mm: np.ndarray | None = None, error_title: str = "ε") -> list[Panel]:
    """The paper's Fig. 2 rows (reference, deformed with contours, |u| in mm), plus an error row (Fig. 3)."""
    lo, hi = -200.0, 300.0  # a soft-tissue CT window in HU
    panels = [Panel("reference", reference_image, lo, hi, labels=reference_labels),
              Panel("deformed", deformed_image, lo, hi, labels=deformed_labels)]
    if displacement_mm is not None:
        panels.append(Panel("true |u|", displacement_mm, 0.0, float(np.nanmax(displacement_mm)) or 1.0,
                            cmap="magma", labels=reference_labels, colorbar="mm"))
    if error_mm is not None:
        top = float(np.nanpercentile(error_mm, 99)) if np.isfinite(error_mm).any() else 1.0
        panels.append(Panel(error_title, error_mm, 0.0, top or 1.0, cmap="inferno", labels=reference_labels,
                            colorbar="mm"))
    return panels
