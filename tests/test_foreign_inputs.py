"""Inputs from outside (lego.mage.quality.FOREIGN_KINDS): off the true surface, as a scanner or another tool
leaves them, and the refinement's trim that keeps a scan's stray points from pulling the fit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lego.assets import load_mage
from lego.mage import refine_latent
from lego.mage.quality import CLOUD_POINTS, FOREIGN_KINDS, OUTLIER_SHARE, VOXEL_PITCH, foreign_inputs
from lego.remesh import closest_point


@pytest.fixture(scope="module")
def true_face(head):
    """An unseen face with an expression, ``(N, 3)`` float64 meters."""
    beta, psi = head.sample_coefficients(1, generator=torch.Generator().manual_seed(77))
    with torch.no_grad():
        return head(beta, psi)[0].double().numpy()


@pytest.fixture(scope="module")
def built(head, true_face):
    rng = np.random.default_rng(0)
    f = head.faces.numpy().astype(np.int64)
    return {k: inp.build(true_face, f, rng) for k, inp in foreign_inputs(head).items()}


def _distance_mm(head, true_face, points):
    return closest_point(true_face, head.faces.numpy(), points)[3] * 1000


def test_every_foreign_kind_lies_near_the_true_face_but_off_its_polygons(head, true_face, built):
    assert set(built) == set(FOREIGN_KINDS)
    for kind in ("loop2_real", "marching", "scan_mask"):
        points, faces = built[kind]
        assert faces is not None and faces.min() >= 0 and faces.max() < len(points), kind
        d = _distance_mm(head, true_face, points)
        assert np.median(d) > 0.05, (kind, np.median(d))  # not projected onto the polygons
        assert np.percentile(d, 95) < 2.5 * VOXEL_PITCH * 1000, (kind, np.percentile(d, 95))
    # The marching-cubes walls sit about half a pitch off the surface, each side.
    d = _distance_mm(head, true_face, built["marching"][0])
    assert 0.25 * VOXEL_PITCH * 1000 < np.median(d) < VOXEL_PITCH * 1000


def test_the_scan_mask_has_holes_and_the_cloud_has_outliers(head, true_face, built):
    face = head.regions["face"].numpy()
    mask_points, _ = built["scan_mask"]
    assert 0.5 * len(face) < len(mask_points) < len(face)  # three holes cut out of the face region
    cloud, faces = built["outlier_cloud"]
    assert faces is None and len(cloud) == CLOUD_POINTS + round(OUTLIER_SHARE * CLOUD_POINTS)
    far = _distance_mm(head, true_face, cloud) > 10.0
    assert 0.5 * OUTLIER_SHARE < far.mean() <= OUTLIER_SHARE + 1e-9


def test_unknown_foreign_kinds_and_bad_trims_are_refused(head, shipped_ds):
    with pytest.raises(ValueError, match="unknown foreign input kinds"):
        foreign_inputs(head, ("photogrammetry",))
    with torch.no_grad():
        z = shipped_ds.encode(*head.sample_coefficients(1, generator=torch.Generator().manual_seed(1)))
    for trim in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="trim"):
            refine_latent(shipped_ds, head, z.detach(), head.v_template.numpy(), steps=1, trim=trim)


def test_the_trim_keeps_outliers_from_pulling_the_fit(head, shipped_ds, true_face, built):
    """The cloud with 5 % outliers, refined from MAGE's latent: trimmed, the fit lands nearer the true face."""
    mage = load_mage("tiny")
    cloud, _ = built["outlier_cloud"]
    z0 = mage.encode(cloud, None, cache=False)
    errors = {}
    for trim in (0.0, 2.5):
        z = refine_latent(shipped_ds, head, z0, cloud, steps=60, trim=trim)
        with torch.no_grad():
            recon = shipped_ds.deform_template(head, z)[0].double().numpy()
        errors[trim] = float(np.sqrt(np.square(recon - true_face).sum(1).mean())) * 1000
    assert errors[2.5] < errors[0.0], errors


def test_stray_points_finds_the_outliers_and_keeps_the_surface(head, true_face, built):
    from lego.remesh import stray_points

    cloud, _ = built["outlier_cloud"]
    far = _distance_mm(head, true_face, cloud) > 5.0
    stray = stray_points(cloud)
    assert stray[~far].sum() == 0 and stray[far].mean() > 0.5  # no surface point, most of the outliers
    assert not stray_points(cloud[~far]).any()
    with pytest.raises(ValueError, match="more than 8 points"):
        stray_points(cloud[:5])
    with pytest.raises(ValueError, match="factor"):
        stray_points(cloud, factor=1.0)


def test_the_stylizer_reads_a_cloud_without_its_stray_points(head, stylizer, true_face, built):
    """``lego stylize`` of the cloud with outliers: warned, and fitted as near the true face as the clean cloud."""
    cloud, _ = built["outlier_cloud"]
    far = _distance_mm(head, true_face, cloud) > 5.0
    with pytest.warns(UserWarning, match="lie far from the rest"):
        z = stylizer.encode(cloud)
    z_clean = stylizer.encode(cloud[~far])
    with torch.no_grad():
        errors = [float(np.sqrt(np.square(stylizer.ds.deform_template(head, w)[0].double().numpy() - true_face)
                                .sum(1).mean())) * 1000 for w in (z, z_clean)]
    assert errors[0] < errors[1] + 0.3, errors  # measured 0.49 against 0.44 mm on 4 faces
