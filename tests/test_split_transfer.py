"""The split transfer (Deformation Transfer of the exemplar's smooth part, its detail copied) and the style
zoo's leave-one-family-out protocol that chose it as the one-shot default."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lego.distill import DistillConfig
from lego.protocol import better_baseline, family_scores, leave_one_family_out, zoo_errors, zoo_faces
from lego.recipes import DEFAULT_RECIPE, RECIPES
from lego.style_zoo import zoo_style
from lego.transfers import SPLIT_SMOOTHING, CopyTransfer, DeformationTransfer, SplitTransfer, make_transfer


@pytest.fixture(scope="module")
def zoo_pair(head):
    """The exemplar identity and its ``regions`` zoo style (seed 0), ``(N, 3)`` float64 meters each."""
    from lego.exemplar import exemplar_coefficients

    with torch.no_grad():
        source = head(*exemplar_coefficients(head))[0]
    return source.double().numpy(), zoo_style("regions", head, source, seed=0).double().numpy()


@pytest.fixture(scope="module")
def unseen(head):
    """Three unseen faces with expressions, ``(3, N, 3)`` float64 meters."""
    beta, psi = head.sample_coefficients(3, generator=torch.Generator().manual_seed(31))
    with torch.no_grad():
        return head(beta, psi).double().numpy()


def test_the_split_gives_the_exemplar_back_and_a_neutral_pair_moves_nothing(head, zoo_pair, unseen):
    source, target = zoo_pair
    split = SplitTransfer(head, source, target)
    np.testing.assert_allclose(split.transfer(source), target, atol=1e-9)
    np.testing.assert_allclose(split.smooth + split.detail, target - source, atol=1e-12)
    still = SplitTransfer(head, source, source)
    np.testing.assert_allclose(still.transfer(unseen), unseen, atol=1e-9)


def test_the_split_runs_from_deformation_transfer_to_the_copy(head, zoo_pair, unseen):
    """``s -> 0`` keeps the whole displacement as the smooth part (DT), ``s -> inf`` none but a translation (copy)."""
    source, target = zoo_pair
    dt = DeformationTransfer(source, target, head.faces).transfer(unseen)
    copy = CopyTransfer(source, target).transfer(unseen)
    assert np.abs(dt - copy).max() > 1e-3  # the two limits are far apart here (millimetres)
    np.testing.assert_allclose(SplitTransfer(head, source, target, smoothing=1e-4).transfer(unseen), dt, atol=1e-6)
    np.testing.assert_allclose(SplitTransfer(head, source, target, smoothing=1e3).transfer(unseen), copy, atol=1e-6)
    middle = SplitTransfer(head, source, target).transfer(unseen)
    assert np.abs(middle - dt).max() > 1e-4 and np.abs(middle - copy).max() > 1e-4


def test_the_split_follows_a_moved_face_and_keeps_its_type(head, zoo_pair, unseen):
    source, target = zoo_pair
    split = make_transfer("split", head, source, target)
    shift = np.array([0.01, -0.02, 0.005])
    np.testing.assert_allclose(split.transfer(unseen + shift), split.transfer(unseen) + shift, atol=1e-7)
    out = split.transfer(torch.as_tensor(unseen[0], dtype=torch.float32))
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32 and out.shape == unseen[0].shape
    np.testing.assert_allclose(split.displacement(unseen), split.transfer(unseen) - unseen, atol=1e-12)


@pytest.mark.parametrize("smoothing", [0.0, -0.25, float("nan"), float("inf"), True, "0.25"])
def test_a_bad_detail_length_is_refused(head, zoo_pair, smoothing):
    source, target = zoo_pair
    with pytest.raises(ValueError, match="smoothing"):
        SplitTransfer(head, source, target, smoothing=smoothing)


def test_bad_pairs_and_settings_are_refused(head, zoo_pair):
    source, target = zoo_pair
    with pytest.raises(ValueError, match="template topology"):
        SplitTransfer(head, source[:-1], target[:-1])
    with pytest.raises(ValueError, match="NaN"):
        SplitTransfer(head, source, np.where(np.arange(len(target))[:, None] == 7, np.nan, target))
    with pytest.raises(ValueError, match="only 'split'"):
        make_transfer("dt", head, source, target, smoothing=0.3)
    with pytest.raises(ValueError, match="topology"):
        SplitTransfer(head, source, target).transfer(source[:-3])
    with pytest.raises(ValueError, match="smoothing"):
        DistillConfig(transfer="split", smoothing=0.0)


def test_the_one_shot_default_is_the_split_at_the_protocol_s_length():
    entry = RECIPES[DEFAULT_RECIPE]
    assert DEFAULT_RECIPE == "oneshot" and not entry.validated and entry.method == "distill"
    assert (entry.config.transfer, entry.config.smoothing) == ("split", SPLIT_SMOOTHING)


def test_the_split_matches_the_better_baseline_where_each_baseline_loses(head):
    """On the tiny head, 4 unseen faces neutral and with expressions: Taubin smoothing (the copy's
    family: DT leaves 0.20 / 0.37 of it, the copy 0.14 / 0.25) and region rescaling (DT's: the copy
    leaves 0.151 / 0.266, DT 0.137 / 0.223). The split is within 0.02 of the better one on both and
    well ahead of the worse (measured: 0.140 / 0.257 and 0.137 / 0.227 on 10 faces, 3 seeds)."""
    faces = tuple(v[:4] for v in zoo_faces(head))
    transfers = {name: (lambda m, s, t, n=name: make_transfer(n, m, s, t)) for name in ("copy", "dt", "split")}
    errors = zoo_errors(head, transfers, families=("smooth", "regions"), seeds=(0,), faces=faces)
    assert all(len(errors[n][f][k]) == 4 for n in errors for f in errors[n] for k in ("neutral", "expressive"))
    for family in ("smooth", "regions"):
        for kind in ("neutral", "expressive"):
            copy, dt, split = (float(np.mean(errors[n][family][kind])) for n in ("copy", "dt", "split"))
            assert split < min(copy, dt) + 0.02 and split < max(copy, dt) - 0.005, (family, kind, copy, dt, split)
    assert np.mean(errors["dt"]["smooth"]["neutral"]) > np.mean(errors["copy"]["smooth"]["neutral"]) + 0.03


def test_leave_one_family_out_chooses_on_the_other_families_only():
    scores = {"a": {"f1": 0.1, "f2": 0.5, "f3": 0.1}, "b": {"f1": 0.2, "f2": 0.2, "f3": 0.2},
              "copy": {"f1": 0.3, "f2": 0.3, "f3": 0.05}, "dt": {"f1": 0.15, "f2": 0.6, "f3": 0.4}}
    held = {c.family: (c.chosen, c.score) for c in leave_one_family_out(scores, ["a", "b"])}
    # f1 out: a's mean on f2, f3 is 0.3, b's 0.2 -> b. f2 out: a 0.1 < b 0.2 -> a, which scores 0.5 there.
    assert held == {"f1": ("b", 0.2), "f2": ("a", 0.5), "f3": ("b", 0.2)}
    assert better_baseline(scores) == {"f1": 0.15, "f2": 0.3, "f3": 0.05}
    with pytest.raises(ValueError, match="without scores"):
        leave_one_family_out(scores, ["a", "zz"])
    with pytest.raises(ValueError, match="at least two families"):
        leave_one_family_out({"a": {"f1": 0.1}}, ["a"])
    with pytest.raises(ValueError, match="same families"):
        leave_one_family_out({"a": {"f1": 0.1, "f2": 0.2}, "b": {"f1": 0.1}}, ["a", "b"])
    with pytest.raises(ValueError, match="at least one candidate"):
        leave_one_family_out(scores, [])
    errors = {"a": {"f1": {"neutral": [0.1, 0.3], "expressive": [0.4]}}}
    assert family_scores(errors)["a"]["f1"] == pytest.approx(0.3)


def test_zoo_errors_refuses_what_it_cannot_score(head):
    with pytest.raises(ValueError, match="unknown zoo families"):
        zoo_errors(head, {"copy": lambda m, s, t: CopyTransfer(s, t)}, families=("gargoyles",))
    with pytest.raises(ValueError, match="at least one transfer"):
        zoo_errors(head, {})
