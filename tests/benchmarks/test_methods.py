"""Reference methods recover a known smooth displacement in the ``inverse`` convention."""
import numpy as np
import pytest
import SimpleITK as sitk
from scipy import ndimage

from benchmarks import methods
from benchmarks.methods.fluid import compose

SPACING = (2.0, 2.0, 2.5)


@pytest.fixture(scope="module")
def pair():
    """reference (moving), deformed (fixed) with deformed(y) = reference(y + w(y)), and w."""
    shape = (24, 28, 32)
    rng = np.random.default_rng(3)
    ref = ndimage.gaussian_filter(rng.normal(size=shape), 2.0)
    ref = 300.0 * ref / ref.std()
    zz, yy, xx = np.meshgrid(*(np.arange(n) for n in shape), indexing="ij")
    bump = np.exp(-((xx - 16) ** 2 + (yy - 14) ** 2 + (zz - 12) ** 2) / (2 * 6.0 ** 2))
    w = np.stack([3.0 * bump, -2.0 * bump, 1.5 * bump], axis=-1)  # mm, physical (x, y, z)
    coords = [zz + w[..., 2] / SPACING[2], yy + w[..., 1] / SPACING[1], xx + w[..., 0] / SPACING[0]]
    dfm = ndimage.map_coordinates(ref, coords, order=3, mode="nearest")
    images = []
    for a in (ref, dfm):
        im = sitk.GetImageFromArray(a.astype(np.float32))
        im.SetSpacing(SPACING)
        im.SetOrigin((-10.0, 5.0, 0.0))
        images.append(im)
    return images[0], images[1], w


def _error(field, w):
    mask = np.linalg.norm(w, axis=-1) > 1.0
    return np.linalg.norm(sitk.GetArrayFromImage(field) - w, axis=-1)[mask].mean(), \
        np.linalg.norm(w, axis=-1)[mask].mean()


@pytest.mark.parametrize("name,params", [
    ("demons", {"iterations": 40, "levels": 2}),
    ("diffeomorphic-demons", {"iterations": 40, "levels": 2}),
    ("symmetric-demons", {"iterations": 40, "levels": 2}),
    ("fluid-like-demons", {"iterations": 40, "levels": 2}),
    ("level-set", {"iterations": 40, "levels": 2}),
    ("viscous-fluid", {"iterations": 40, "levels": 2}),
])
def test_method_recovers_the_inverse_field(pair, name, params):
    ref, dfm, w = pair
    res = methods.run(name, ref, dfm, params)
    assert res.field.GetSize() == dfm.GetSize() and res.field.GetOrigin() == dfm.GetOrigin()
    assert res.field.GetPixelID() == sitk.sitkVectorFloat64 and res.runtime_s > 0
    err, mag = _error(res.field, w)
    assert err < 0.5 * mag, f"{name}: error {err:.2f} mm against |w| {mag:.2f} mm"
    assert res.params["iterations"] == 40


def test_identity_is_zero_and_the_floor(pair):
    ref, dfm, w = pair
    res = methods.run("identity", ref, dfm)
    assert not sitk.GetArrayFromImage(res.field).any()
    err, mag = _error(res.field, w)
    assert err == pytest.approx(mag)


def test_params_are_validated_not_ignored():
    with pytest.raises(ValueError):
        methods.parse_params("demons", {"iteration": 3})
    with pytest.raises(ValueError):
        methods.parse_params("viscous-fluid", {"regrid_jacobian": 1.5})
    with pytest.raises(KeyError, match="viscous-fluid"):
        methods.get("nope")


def test_compose_is_the_map_composition():
    """(φ_base ∘ φ_inc)(y) − y for two translations is their sum, exactly (constant fields)."""
    a = np.broadcast_to(np.array([1.0, -0.5, 0.25], np.float32)[:, None, None, None], (3, 6, 7, 8)).copy()
    b = np.broadcast_to(np.array([0.5, 0.5, -1.0], np.float32)[:, None, None, None], (3, 6, 7, 8)).copy()
    np.testing.assert_allclose(compose(a, b, (1.0, 1.0, 1.0)), a + b, rtol=1e-6)


def test_fluid_regrids_when_the_jacobian_falls(pair):
    ref, dfm, _ = pair
    res = methods.run("viscous-fluid", ref, dfm, {"iterations": 30, "levels": 1, "regrid_jacobian": 0.999,
                                                  "max_step": 1.0})
    assert sum(res.info["regrids"]) > 0
    a = sitk.GetArrayFromImage(res.field)
    assert np.isfinite(a).all()
