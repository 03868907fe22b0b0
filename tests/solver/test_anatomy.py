"""Synthetic pelvis: determinism per seed, anatomical layout, low prostate contrast, CT content, noise NPS."""
import numpy as np
import pytest
from scipy import ndimage

from solver import labels as L
from solver.anatomy import build_anatomy, export_anatomy, read_imported
from solver.anatomy.report import prostate_contrast
from solver.imaging import ct_noise
from solver.scene import Filling, GridSpec, ImportedAnatomy, Scene

GRID = GridSpec(size=(48, 36, 44), spacing=(4.0, 4.0, 4.0))


def _scene(seed=0, grid=GRID, **filling):
    return Scene(case_id="t", grid=grid, anatomy={"kind": "synthetic", "seed": seed, "filling": filling})


@pytest.fixture(scope="module")
def anat0():
    return build_anatomy(_scene(0))


def test_deterministic_per_seed(anat0):
    again = build_anatomy(_scene(0))
    assert np.array_equal(again.labels, anat0.labels) and np.array_equal(again.image, anat0.image)
    other = build_anatomy(_scene(1))
    assert not np.array_equal(other.labels, anat0.labels)


def _centroid(a, lid):
    return a.grid.voxel_centers()[np.isin(a.labels, lid)].mean(axis=0)


def test_every_tissue_is_present_and_has_a_material(anat0):
    sc = _scene(0)
    for lid, t in L.TISSUES.items():
        if lid != L.OUTSIDE:
            assert (anat0.labels == lid).any(), t.name
        m = sc.materials[lid]
        assert (m.name, m.role, m.E_kPa, m.nu) == (t.name, t.role, t.E_kPa, t.nu)
        assert sc.image.hu[lid] == t.hu


def test_layout(anat0):
    a = anat0
    p, b, r = _centroid(a, L.PROSTATE), _centroid(a, L.BLADDER_LUMEN), _centroid(a, L.RECTUM)
    assert b[2] > p[2] + 20 and r[1] > p[1] + 15          # bladder superior, rectum posterior (LPS)
    x = a.grid.voxel_centers()
    bone = a.labels == L.BONE
    assert (bone & (x[..., 1] < p[1] - 20) & (np.abs(x[..., 0]) < 10)).any()   # pubic symphysis anterior
    assert (bone & (x[..., 1] > r[1] + 10) & (np.abs(x[..., 0]) < 10)).any()   # sacrum posterior
    assert (bone & (np.abs(x[..., 0]) > 70)).any()                              # femoral heads lateral
    # muscles on the correct side of the prostate: obturator internus lateral, levator ani beside it
    oi, la = _centroid(a, L.OBTURATOR_INTERNUS), x[a.labels == L.LEVATOR_ANI]
    assert np.abs(x[a.labels == L.OBTURATOR_INTERNUS][:, 0]).min() > 25
    assert np.abs(la[:, 0]).min() < np.abs(x[a.labels == L.OBTURATOR_INTERNUS][:, 0]).min()
    assert abs(oi[0]) < 5  # both sides
    # fat compartments: mesorectal behind the rectum, ischiorectal lateral and below the prostate centre
    assert _centroid(a, L.MESORECTAL_FAT)[1] > r[1]
    isr = x[a.labels == L.ISCHIORECTAL_FAT]
    assert np.median(np.abs(isr[:, 0])) > 20 and np.median(isr[:, 2]) < p[2]


def test_rectum_is_curved_and_holds_gas_and_stool(anat0):
    a = anat0
    x = a.grid.voxel_centers()
    rect = np.isin(a.labels, (L.RECTUM, L.RECTUM_LUMEN))
    ks = [k for k in range(rect.shape[0]) if rect[k].sum() > 3]
    cy = np.array([x[k][rect[k]][:, 1].mean() for k in ks])
    assert np.ptp(cy) > 10                                   # follows the sacral curve, not a straight tube
    lum = a.image[a.labels == L.RECTUM_LUMEN]
    assert (lum < -500).mean() > 0.05 and (lum > -200).mean() > 0.2     # gas and stool
    zg = x[..., 2][(a.labels == L.RECTUM_LUMEN) & (a.image < -500)]
    zl = x[..., 2][a.labels == L.RECTUM_LUMEN]
    frac = [((zg >= lo) & (zg < lo + 24)).sum() / max(((zl >= lo) & (zl < lo + 24)).sum(), 1)
            for lo in np.arange(zl.min(), zl.max(), 24)]
    assert np.ptp(frac) > 0.1                                # the gas share varies along the rectum


def test_bladder_follows_its_filling():
    vols = []
    for v in (100.0, 250.0):
        a = build_anatomy(_scene(0, bladder_volume_ml=v))
        vols.append((a.labels == L.BLADDER_LUMEN).sum() * 64e-3)
        assert 0.7 * v < vols[-1] < 1.3 * v
    assert vols[1] > 2.0 * vols[0]


def test_walls_close_the_lumens_and_prostate_is_free(anat0):
    lab = anat0.labels
    for lumen, wall in ((L.BLADDER_LUMEN, L.BLADDER), (L.RECTUM_LUMEN, L.RECTUM)):
        ring = ndimage.binary_dilation(lab == lumen) & (lab != lumen)
        assert set(np.unique(lab[ring])) <= {wall}
    near = ndimage.binary_dilation(lab == L.PROSTATE, iterations=1) & (lab != L.PROSTATE)
    assert not np.isin(lab[near], (L.BLADDER, L.RECTUM, L.BONE)).any()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_prostate_has_low_contrast_and_few_fat_neighbours(seed):
    a = build_anatomy(_scene(seed, grid=GridSpec(size=(96, 72, 88), spacing=(2.0,) * 3)))
    c = prostate_contrast(a.labels, a.image)
    assert c["fat_fraction"] < 0.35            # was 0.77-0.79 in the v1 anatomy
    assert abs(c["contrast_hu"]) < 30.0


def test_ct_intensities(anat0):
    a = anat0
    med = {lid: float(np.median(a.image[a.labels == lid])) for lid in (L.FAT, L.SOFT_TISSUE, L.BONE, L.GLUTEUS)}
    assert med[L.FAT] < -50 < med[L.SOFT_TISSUE] - 80 < med[L.BONE]
    assert med[L.GLUTEUS] > med[L.SOFT_TISSUE]                 # muscle a little denser than soft tissue
    bone = a.labels == L.BONE
    depth = ndimage.distance_transform_edt(bone)
    rim, marrow = a.image[bone & (depth <= 1)], a.image[bone & (depth >= 2)]
    assert rim.mean() > marrow.mean() + 200 and marrow.std() > 30      # cortex around textured marrow
    assert a.image[a.labels == L.SOFT_TISSUE].std() > 3


def _radial_nps(n, grid):
    P = np.abs(np.fft.fft2(n, axes=(1, 2))) ** 2
    P = P.mean(axis=0)
    fy = np.fft.fftfreq(grid.shape[1], grid.spacing[1])[:, None]
    fx = np.fft.fftfreq(grid.shape[2], grid.spacing[0])[None, :]
    f = np.sqrt(fx ** 2 + fy ** 2) / (0.5 / grid.spacing[0])
    band = lambda lo, hi: P[(f >= lo) & (f < hi)].mean()  # noqa: E731
    return band(0.0, 0.1), band(0.3, 0.6)


def test_ramp_noise_has_a_ct_like_spectrum():
    grid = GridSpec(size=(64, 64, 16), spacing=(2.0, 2.0, 2.0)).to_grid()
    rng = np.random.default_rng(0)
    ramp, white = ct_noise(grid, 10.0, rng, "ramp"), ct_noise(grid, 10.0, rng, "white")
    assert abs(ramp.std() - 10.0) < 1e-3 and abs(white.std() - 10.0) < 1e-3
    lo, mid = _radial_nps(ramp, grid)
    assert lo < 0.4 * mid                       # ramp: little power near DC (|f| W(f): ~0.3 of mid band)
    lo_w, mid_w = _radial_nps(white, grid)
    assert 0.7 < lo_w / mid_w < 1.4
    # slices are reconstructed independently: no correlation along z
    assert abs(np.corrcoef(ramp[:-1].ravel(), ramp[1:].ravel())[0, 1]) < 0.02
    # in-plane neighbours are correlated (a blotchy texture), unlike white noise
    assert abs(np.corrcoef(ramp[:, :, :-1].ravel(), ramp[:, :, 1:].ravel())[0, 1]) > 0.1


@pytest.mark.parametrize("ext", [".nii.gz", ".mha"])
def test_imported_round_trip(anat0, tmp_path, ext):
    lp, ip = export_anatomy(anat0, tmp_path, ext)
    imp = ImportedAnatomy(labels_path=str(lp), image_path=str(ip), label_names=dict(L.PELVIS_LABELS))
    back = read_imported(imp)
    assert not back.grid.mismatch(anat0.grid)
    assert np.array_equal(back.labels, anat0.labels)
    assert np.array_equal(back.image, anat0.image)


def test_imported_names_map_to_roles(anat0, tmp_path):
    lp, ip = export_anatomy(anat0, tmp_path)
    names = {k: f"my_{v}" for k, v in L.PELVIS_LABELS.items()}
    roles = {v: [f"my_{v}"] for v in L.PELVIS_LABELS.values() if v != "outside"}
    roles.pop("fat")  # unlisted names become soft tissue
    back = read_imported(ImportedAnatomy(labels_path=str(lp), image_path=str(ip), label_names=names, roles=roles))
    expect = anat0.labels.copy()
    expect[expect == L.FAT] = L.SOFT_TISSUE
    assert np.array_equal(back.labels, expect)


def test_filling_is_validated():
    with pytest.raises(ValueError):
        Filling(bladder_volume_ml=5.0)


def test_slice_plot_is_written(anat0, tmp_path):
    from PIL import Image

    from solver.anatomy.report import plot_slices
    path = plot_slices(anat0, tmp_path / "slices.png")
    with Image.open(path) as im:
        w, h = im.size
        px = np.asarray(im.convert("L"), float)
    assert w > 800 and h > 500 and px.std() > 20      # three views, two windows, not a blank canvas
