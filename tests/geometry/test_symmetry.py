"""Symmetric equivalents of a pose and the canonical member of a symmetry class."""

import math

import pytest
import torch

from mrpe_dr.geometry import canonical_symmetric_pose, geodesic_distance, symmetric_poses
from mrpe_dr.geometry.rotations import axis_angle_to_matrix, random_rotations

DTYPES = [torch.float32, torch.float64]


def rot_z(a, dtype=torch.float64):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=dtype)


def z_group(n, dtype=torch.float64):
    """The n rotations about z by 2 pi k / n (a discretised continuous symmetry), no offset."""
    return torch.stack([rot_z(2 * math.pi * k / n, dtype) for k in range(n)]), torch.zeros(n, 3, dtype=dtype)


@pytest.mark.parametrize("dtype", DTYPES)
def test_symmetric_poses_hand_case(dtype):
    R = rot_z(0.3, dtype)
    t = torch.tensor([0.1, -0.2, 0.5], dtype=dtype)
    sym_R = torch.stack([torch.eye(3, dtype=dtype), torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=dtype))])
    sym_t = torch.tensor([[0.0, 0.0, 0.0], [0.02, -0.01, 0.0]], dtype=dtype)
    R_all, t_all = symmetric_poses(R, t, sym_R, sym_t)
    assert R_all.shape == (2, 3, 3) and t_all.shape == (2, 3)
    torch.testing.assert_close(R_all[0], R)
    torch.testing.assert_close(R_all[1], rot_z(0.3 + math.pi, dtype))
    torch.testing.assert_close(t_all[1], t + R @ sym_t[1])
    # both poses put every model point at the same camera point as its symmetric counterpart
    x = torch.tensor([[0.03, 0.01, -0.02], [-0.01, 0.04, 0.01]], dtype=dtype)
    cam0 = x @ R.T + t
    cam1 = (x - sym_t[1]) @ sym_R[1] @ R_all[1].T + t_all[1]  # the point R_s^T (x - t_s) under pose 1
    torch.testing.assert_close(cam1, cam0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_canonical_discrete_flip_hand_case(dtype):
    """180 deg about z: R_z(170 deg) is closer to the identity as R_z(-10 deg) = R_z(170) R_z(180)."""
    sym_R, sym_t = z_group(2, dtype)
    sym_t[1] = torch.tensor([0.02, -0.01, 0.0], dtype=dtype)
    R = rot_z(math.radians(170), dtype)
    t = torch.tensor([0.0, 0.0, 0.6], dtype=dtype)
    R_c, t_c, idx = canonical_symmetric_pose(R, t, sym_R, sym_t)
    assert int(idx) == 1
    torch.testing.assert_close(R_c, rot_z(math.radians(-10), dtype))
    torch.testing.assert_close(t_c, t + R @ sym_t[1])
    # R_z(10 deg) is its own canonical member
    R_c, t_c, idx = canonical_symmetric_pose(rot_z(math.radians(10), dtype), t, sym_R, sym_t)
    assert int(idx) == 0 and torch.equal(t_c, t)


@pytest.mark.parametrize("dtype", DTYPES)
def test_canonical_continuous_removes_the_spin(dtype):
    """Viewed through a tilt R_x(a), a spin about the symmetry axis is taken out: R_x(a) R_z(b)
    -> R_x(a) (b on the 72-step lattice)."""
    sym_R, sym_t = z_group(72, dtype)
    tilt = axis_angle_to_matrix(torch.tensor([0.5, 0.0, 0.0], dtype=dtype))
    for k in (0, 5, 30, 41, 71):
        R = tilt @ rot_z(2 * math.pi * k / 72, dtype)
        R_c, _, idx = canonical_symmetric_pose(R, torch.zeros(3, dtype=dtype), sym_R, sym_t)
        assert int(idx) == (72 - k) % 72
        torch.testing.assert_close(R_c, tilt)


@pytest.mark.parametrize("dtype", DTYPES)
def test_canonical_depends_on_the_class_only_batched(dtype):
    """Every member of a class has the same canonical pose (a group of symmetries), batched over
    (4, 5) poses with per-pose symmetry sets, and no member is closer to the reference."""
    g = torch.Generator().manual_seed(0)
    sym_R, sym_t = z_group(12, dtype)
    R = random_rotations((4, 5), dtype=dtype, generator=g)
    t = torch.randn(4, 5, 3, dtype=dtype, generator=g)
    S_R = sym_R.expand(4, 5, 12, 3, 3)
    S_t = sym_t.expand(4, 5, 12, 3)
    R_c, t_c, idx = canonical_symmetric_pose(R, t, S_R, S_t)
    assert R_c.shape == (4, 5, 3, 3) and t_c.shape == (4, 5, 3) and idx.shape == (4, 5)
    R_all, _ = symmetric_poses(R, t, S_R, S_t)
    eye = torch.eye(3, dtype=dtype)
    d_c = geodesic_distance(R_c, eye)
    assert bool((d_c[..., None] <= geodesic_distance(R_all, eye) + 1e-9).all())
    for k in (1, 7):
        R_k, t_k, _ = canonical_symmetric_pose(R @ sym_R[k], t, S_R, S_t)
        torch.testing.assert_close(R_k, R_c)
        torch.testing.assert_close(t_k, t_c)


def test_canonical_with_reference_rotation():
    """With R_ref, the member closest to R_ref, not to the identity."""
    sym_R, sym_t = z_group(2)
    R = rot_z(math.radians(10))
    R_c, _, idx = canonical_symmetric_pose(R, torch.zeros(3, dtype=torch.float64), sym_R, sym_t,
                                           R_ref=rot_z(math.radians(150)))
    assert int(idx) == 1
    torch.testing.assert_close(R_c, rot_z(math.radians(190)))
