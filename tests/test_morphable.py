"""MorphableModel: LBS, blend shapes, IO, bad input; the synthetic head's properties."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from conftest import assert_same_data
from scipy.spatial import cKDTree

from lego.assets import head_files, load_model
from lego.heads.tiny import build_tiny_head
from lego.morphable import MorphableModel, batch_rodrigues


def test_shipped_model_is_regenerated_to_a_micrometre(tmp_path):
    out = build_tiny_head().save(tmp_path / "tiny_head.npz")
    assert_same_data(out, head_files("tiny").model_path)


def test_npz_writer_is_byte_reproducible(tmp_path):
    # Same arrays, same bytes (no timestamps, sorted members): exact by construction on any CPU.
    from lego.morphable import write_npz_deterministic

    arrays = load_model("tiny").to_arrays()
    write_npz_deterministic(tmp_path / "b.npz", arrays)
    write_npz_deterministic(tmp_path / "c.npz", dict(reversed(list(arrays.items()))))
    assert (tmp_path / "b.npz").read_bytes() == (tmp_path / "c.npz").read_bytes()


def test_layout_and_sizes(head):
    assert 1500 <= head.n_verts <= 2500
    assert head.n_shape >= 20 and head.n_expr >= 10 and head.n_joints == 5
    assert head.shapedirs.shape == (head.n_verts, 3, head.n_shape + head.n_expr)
    assert head.posedirs.shape == (head.n_verts, 3, 36)
    assert torch.allclose(head.weights.sum(1), torch.ones(head.n_verts), atol=1e-6)
    assert (head.weights >= 0).all()
    assert head.parents == [-1, 0, 1, 1, 1]
    for region in ("left_eye", "right_eye", "nose", "mouth", "chin", "forehead"):
        assert region in head.regions and region in head.landmarks


def test_bases_are_orthogonal_with_decreasing_std(head):
    for block in (head.identity_dirs, head.expression_dirs):
        cols = block.reshape(-1, block.shape[2]).double()
        gram = cols.T @ cols
        std = gram.diag().sqrt()
        off = gram - torch.diag(gram.diag())
        assert off.abs().max() < 1e-6 * std.max() ** 2
        assert (std[1:] <= std[:-1] + 1e-9).all()
        assert len(set(head.component_names["identity"] + head.component_names["expression"])) == head.n_shape + head.n_expr


def test_bases_are_smooth(head):
    # Neighbouring vertices move alike: the mean change of a component's displacement
    # along an edge is a small fraction of its peak displacement.
    edges = trimesh.Trimesh(head.v_template.numpy(), head.faces.numpy(), process=False).edges_unique
    d = head.shapedirs.numpy()
    jump = np.linalg.norm(d[edges[:, 0]] - d[edges[:, 1]], axis=1).mean(0)
    peak = np.linalg.norm(d, axis=1).max(0)
    assert (jump / peak).max() < 0.1


def test_geometry_is_a_head_in_flame_axes(head):
    v = head.v_template.numpy()
    extent = v.max(0) - v.min(0)
    assert 0.15 < extent[0] < 0.22 and 0.25 < extent[1] < 0.4 and 0.2 < extent[2] < 0.28  # meters
    lm = {k: v[i] for k, i in head.landmarks.items()}
    assert lm["nose_tip"][2] == pytest.approx(v[:, 2].max(), abs=0.01)  # the face looks toward +z
    assert lm["forehead"][1] > lm["left_eye"][1] > lm["mouth"][1] > lm["chin"][1]  # y up
    assert lm["left_eye"][0] > 0 > lm["right_eye"][0]
    mesh = trimesh.Trimesh(v, head.faces.numpy(), process=False)
    assert mesh.volume > 0  # faces wound outward
    boundary = trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)
    assert len(boundary) > 0 and v[mesh.edges_sorted[boundary]].reshape(-1, 3)[:, 1].max() < -0.15  # neck opening
    # Mirror symmetric: every vertex has a mirror image among the vertices.
    mirrored = v * np.array([-1, 1, 1])
    assert cKDTree(v).query(mirrored)[0].max() < 1e-6


def test_zero_pose_is_blend_shapes_only(head):
    g = torch.Generator().manual_seed(1)
    beta, psi = head.sample_coefficients(3, generator=g)
    posed = head(beta, psi, torch.zeros(3, 15))
    assert torch.allclose(posed, head.blend_shapes(beta, psi), atol=1e-6)
    assert torch.allclose(head(), head.v_template[None], atol=1e-6)


def test_jaw_rotation_moves_only_jaw_weighted_vertices(head):
    pose = torch.zeros(1, 15)
    pose[0, 6] = 0.3  # jaw about x: opens the mouth
    moved = (head(pose=pose) - head.v_template).norm(dim=-1)[0]
    jaw = head.weights[:, 2]
    assert moved[jaw == 0].max() < 1e-6
    assert moved[jaw > 0.9].min() > 0.005
    chin = head.landmarks["chin"]
    assert head(pose=pose)[0, chin, 1] < head.v_template[chin, 1] - 0.01  # chin goes down


def test_neck_rotation_leaves_the_neck_base_and_is_rigid_above(head):
    pose = torch.zeros(1, 15)
    pose[0, 4] = 0.5  # neck about y: turn the head
    out = head(pose=pose)[0]
    base = head.weights[:, 0] == 1
    assert (out[base] - head.v_template[base]).norm(dim=-1).max() < 1e-6
    # Rigid where the neck joint alone drives a vertex and no pose corrective acts.
    rigid = (head.weights[:, 1] == 1) & (head.posedirs.abs().sum((1, 2)) == 0)
    a, b = out[rigid], head.v_template[rigid]
    exact = "donot_use_mm_for_euclid_dist"  # cdist's matmul trick loses float32 digits
    assert rigid.sum() > 500
    assert torch.allclose(torch.cdist(a, a, compute_mode=exact), torch.cdist(b, b, compute_mode=exact), atol=2e-6)


def test_joints_follow_identity(head):
    _, joints = head(return_joints=True)
    assert torch.allclose(joints[0], head.J_regressor @ head.v_template, atol=1e-6)
    beta = torch.zeros(1, head.n_shape)
    beta[0, 0] = 2.0
    _, wide = head(beta, return_joints=True)
    assert not torch.allclose(wide, joints)


def test_rodrigues_is_a_rotation():
    aa = torch.randn(10, 3, generator=torch.Generator().manual_seed(0))
    r = batch_rodrigues(aa)
    assert torch.allclose(r @ r.transpose(1, 2), torch.eye(3).expand(10, 3, 3), atol=1e-5)
    assert torch.allclose(torch.linalg.det(r), torch.ones(10), atol=1e-5)


def test_gradients_reach_coefficients(head):
    beta = torch.zeros(1, head.n_shape, requires_grad=True)
    pose = torch.zeros(1, 15, requires_grad=True)
    head(beta, None, pose).square().sum().backward()
    assert beta.grad.abs().sum() > 0 and pose.grad.abs().sum() > 0


def test_save_load_round_trip(head, tmp_path):
    path = head.save(tmp_path / "m.npz")
    back = MorphableModel.load(path)
    for key in ("v_template", "faces", "shapedirs", "posedirs", "J_regressor", "weights"):
        assert torch.equal(getattr(back, key), getattr(head, key))
    assert back.landmarks == head.landmarks and back.component_names == head.component_names


def test_bad_input_is_rejected(head, tmp_path):
    with pytest.raises(ValueError, match="NaN"):
        head(torch.full((1, head.n_shape), float("nan")))
    with pytest.raises(ValueError, match="columns"):
        head(torch.zeros(1, head.n_shape + 1))
    with pytest.raises(ValueError, match="B = 2"):
        head(torch.zeros(2, 3), torch.zeros(1, 3))
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip at all")
    with pytest.raises(ValueError, match="not a lego"):
        MorphableModel.load(garbage)
    with pytest.raises(FileNotFoundError):
        MorphableModel.load(tmp_path / "missing.npz")
    arrays = head.to_arrays()
    bad_faces = arrays["faces"].copy()
    bad_faces[0, 0] = head.n_verts + 5
    with pytest.raises(ValueError, match="outside"):
        MorphableModel(arrays["v_template"], bad_faces, arrays["shapedirs"], head.n_shape, arrays["posedirs"],
                       arrays["J_regressor"], arrays["weights"], arrays["kintree_table"], head.regions)
    nan_verts = arrays["v_template"].copy()
    nan_verts[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        MorphableModel(nan_verts, arrays["faces"], arrays["shapedirs"], head.n_shape, arrays["posedirs"],
                       arrays["J_regressor"], arrays["weights"], arrays["kintree_table"], head.regions)
