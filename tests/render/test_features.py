"""FeatureRenderer: geometry of the rendered features against the camera model (K, R, t)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from render_testlib import asymmetric_mesh, intrinsics, rotation

from mrpe_dr.geometry.camera import project_points, transform_points

H, W = 96, 128
# fx != fy and off-centre principal points in both axes (object ~13 cm at ~0.5 m)
CAMERAS = [
    (intrinsics(330.0, 390.0, 61.3, 45.6), rotation([0.4, -1.1, 0.3]), [0.004, -0.006, 0.52]),
    (intrinsics(360.0, 300.0, 70.1, 52.2), rotation([2.0, 0.7, -1.5]), [-0.01, 0.008, 0.47]),
    (intrinsics(400.0, 430.0, 67.0, 50.5, skew=3.0), rotation([-0.3, 2.8, 1.0]), [0.0, 0.0, 0.6]),
]


def _render_one(renderer, obj_id, K, R, t, **kw):
    out = renderer.render([obj_id], torch.tensor(R)[None], torch.tensor(t)[None],
                          torch.tensor(K)[None], H, W, **kw)
    return {k: v[0] for k, v in out.items()}


@pytest.mark.parametrize("cam", range(len(CAMERAS)))
def test_vertices_project_into_mask(renderer, meshes, cam):
    K, R, t = CAMERAS[cam]
    out = _render_one(renderer, 1, K, R, t)
    mask = out["mask"][0].numpy() > 0.5
    assert 200 < mask.sum() < H * W - 200
    v = torch.tensor(np.asarray(meshes[1].vertices))
    uv = project_points(v, torch.tensor(K), torch.tensor(R), torch.tensor(t)).numpy()
    ij = np.floor(uv).astype(int)
    inside = (ij[:, 0] >= 0) & (ij[:, 0] < W) & (ij[:, 1] >= 0) & (ij[:, 1] < H)
    assert inside.all()
    import scipy.ndimage as ndi

    # border pixels: their 3x3 neighbourhood holds object and background. A vertex on the
    # silhouette lands in one of them and may miss the pixel-centre ray; every other vertex must
    # land on the mask (all surface points project into the amodal silhouette)
    box3 = np.ones((3, 3), dtype=bool)
    border = ndi.binary_dilation(mask, box3) & ~ndi.binary_erosion(mask, box3)
    on_border = border[ij[:, 1], ij[:, 0]]
    assert (~on_border).mean() > 0.5  # the test is not vacuous
    on_mask = mask[ij[:, 1], ij[:, 0]]
    assert on_mask[~on_border].mean() >= 0.99
    assert ndi.binary_dilation(mask, box3)[ij[:, 1], ij[:, 0]].all()
    # and the mask is not much larger than the projected object (no shift, no flip): almost every
    # interior mask pixel has a vertex projection within 2 pixels
    hit = np.zeros_like(mask)
    hit[ij[:, 1], ij[:, 0]] = True
    near_vertex = ndi.binary_dilation(hit, iterations=2)
    interior = ndi.binary_erosion(mask)
    assert near_vertex[interior].mean() > 0.95


@pytest.mark.parametrize("cam", range(len(CAMERAS)))
def test_coordinates_reproject_to_their_pixel(renderer, cam):
    K, R, t = CAMERAS[cam]
    out = _render_one(renderer, 1, K, R, t)
    c, s = renderer.norm_params[1]
    mask = out["mask"][0] > 0.5
    vv, uu = torch.nonzero(mask, as_tuple=True)
    p = out["coords"][:, vv, uu].T.double() * s + torch.tensor(c)  # metres, object frame
    uv = project_points(p, torch.tensor(K), torch.tensor(R), torch.tensor(t))
    centre = torch.stack([uu, vv], -1).double() + 0.5
    err = (uv - centre).abs()
    # inside the pixel square, and in fact on the pixel-centre ray (float32 coordinates)
    assert bool((err < 0.5).all())
    assert float(err.max()) < 2e-3
    # depth is the camera z of that point
    z = transform_points(p, torch.tensor(R), torch.tensor(t))[:, 2]
    torch.testing.assert_close(out["depth"][0, vv, uu].double(), z, atol=2e-6, rtol=0)
    # background is zero everywhere
    assert float(out["coords"][:, ~mask].abs().max()) == 0.0
    assert float(out["depth"][0][~mask].abs().max()) == 0.0
    assert float(out["coords"].abs().max()) <= 1.0 + 1e-5


def _plane(size=0.4) -> trimesh.Trimesh:
    v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], dtype=np.float64) * size / 2
    return trimesh.Trimesh(v, np.array([[0, 1, 2], [0, 2, 3]]), process=False)


def test_depth_is_camera_z_not_ray_length():
    from mrpe_dr.render import FeatureRenderer

    half = 1.5
    fr = FeatureRenderer({3: _plane(2 * half)})
    K = intrinsics(110.0, 125.0, 60.7, 50.2)  # wide field of view: ray length >> z at the edges
    R0, t0 = np.eye(3), np.array([0.0, 0.0, 0.7])
    R1 = rotation([0.3, -0.2, 0.0])  # tilted plane
    t1 = np.array([0.02, -0.01, 0.6])
    out = fr.render([3, 3], torch.tensor(np.stack([R0, R1])), torch.tensor(np.stack([t0, t1])),
                    torch.tensor(K), H, W)
    assert bool((out["mask"][0] > 0.5).all())
    torch.testing.assert_close(out["depth"][0], torch.full((1, H, W), 0.7), atol=1e-6, rtol=0)
    # tilted plane: camera-frame plane n.x = n.t with n = R e_z; the ray x = z K^-1 (u, v, 1) hits
    # at z = n.t / n.(K^-1 (u, v, 1))
    n = R1[:, 2]
    vv, uu = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    d = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(K).T
    z = (n @ t1) / (d @ n)
    p_plane = (z[..., None] * d - t1) @ R1  # hit point in the plane's frame
    on_plane = (z > 0) & (np.abs(p_plane[..., :2]) < half).all(-1)
    assert on_plane.mean() > 0.95
    np.testing.assert_array_equal(out["mask"][1, 0].numpy() > 0.5, on_plane)
    np.testing.assert_allclose(out["depth"][1, 0].numpy()[on_plane], z[on_plane], atol=3e-6, rtol=0)
    ray_len = z * np.linalg.norm(d, axis=-1)
    assert np.abs(ray_len - z)[on_plane].max() > 0.1  # the test can tell z from ray length


def test_modal_mask_with_half_occluder():
    """A plane between camera and object covering the half-space x_cam < 0 hides exactly the
    pixels whose centres lie left of cx; the same plane behind the object hides nothing."""
    from mrpe_dr.render import FeatureRenderer

    K, R, t = CAMERAS[0]
    cx = K[0, 2]  # 61.3: no pixel centre on the occluder's edge
    fr = FeatureRenderer({1: asymmetric_mesh(), 3: _plane(1.0)})
    # the plane (z = 0, |x|, |y| <= 0.5 in its frame) facing the camera, its right edge on the
    # optical axis: it covers x_cam in [-1, 0] at z_cam = 0.3 (in front of the object at ~0.5 m)
    R_occ = np.eye(3)
    t_occ = np.array([-0.5, 0.0, 0.3])
    t_back = np.array([-0.5, 0.0, 0.9])
    occ = [[(3, R_occ, t_occ)], [(3, R_occ, t_back)], []]
    out = fr.render([1, 1, 1], torch.tensor(np.stack([R] * 3)), torch.tensor(np.stack([t] * 3)),
                    torch.tensor(K), H, W, occluders=occ)
    mask = out["mask"][:, 0] > 0.5
    visib = out["mask_visib"][:, 0] > 0.5
    assert bool((mask[0] == mask[1]).all()) and bool((mask[0] == mask[2]).all())
    cols = torch.arange(W)[None, :].expand(H, W)
    expected = mask[0] & (cols + 0.5 > cx)
    assert int(mask[0].sum() - expected.sum()) > 100  # the occluder really hides something
    assert bool((visib[0] == expected).all())
    assert bool((visib[1] == mask[1]).all())  # behind: nothing hidden
    assert bool((visib[2] == mask[2]).all())  # no occluder
    # the amodal features do not change with occluders
    torch.testing.assert_close(out["coords"][0], out["coords"][2])
    torch.testing.assert_close(out["depth"][0], out["depth"][2])


def test_modal_mask_rotated_occluder_matches_scene_geometry(renderer, meshes):
    """Occluder = the box at its own (rotated) pose; expected modal mask from two independent
    single-object renders: the target is hidden where the box is in front of it."""
    K, R, t = CAMERAS[1]
    R_b = rotation([0.7, 0.2, -0.4])
    t_b = np.array(t) + np.array([0.02, 0.01, -0.1])
    out = renderer.render([1], torch.tensor(R)[None], torch.tensor(t)[None], torch.tensor(K)[None],
                          H, W, occluders=[[(7, R_b, t_b)]])
    tgt = _render_one(renderer, 1, K, R, t)
    box = _render_one(renderer, 7, K, R_b, t_b)
    in_front = (box["mask"][0] > 0.5) & (box["depth"][0] < tgt["depth"][0])
    expected = (tgt["mask"][0] > 0.5) & ~in_front
    got = out["mask_visib"][0, 0] > 0.5
    assert 50 < int(((tgt["mask"][0] > 0.5) & in_front).sum())
    assert bool((got == expected).all())


def test_batch_of_several_objects_equals_single_renders(renderer):
    Ks = np.stack([CAMERAS[i][0] for i in (0, 1, 2, 0)])
    Rs = np.stack([CAMERAS[i][1] for i in (0, 1, 2, 2)])
    ts = np.stack([CAMERAS[i][2] for i in (0, 1, 2, 1)])
    ids = [1, 7, 1, 7]
    out = renderer.render(torch.tensor(ids), torch.tensor(Rs), torch.tensor(ts), torch.tensor(Ks),
                          H, W)
    assert out["coords"].shape == (4, 3, H, W) and out["mask"].shape == (4, 1, H, W)
    assert out["coords"].dtype == torch.float32
    for b in range(4):
        one = _render_one(renderer, ids[b], Ks[b], Rs[b], ts[b])
        for k in one:
            assert torch.equal(out[k][b], one[k]), k
    # views of the box differ from views of the torus: the object id is really used
    assert not torch.equal(out["mask"][1], out["mask"][3])


def test_box_coordinates_are_normalized_bbox(renderer, meshes):
    """The box's visible faces carry coordinates +-1 on its largest axis (bbox normalization)."""
    c, s = renderer.norm_params[7]
    np.testing.assert_allclose(c, [0.01, -0.005, 0.002], atol=1e-12)
    np.testing.assert_allclose(s, 0.04, atol=1e-12)
    # look at the box's +z face (extent 0.08 -> normalized z = +1) from the front
    R = rotation([np.pi, 0.0, 0.0])  # object +z towards the camera
    t = np.array([0.0, 0.0, 0.5])
    out = _render_one(renderer, 7, intrinsics(500.0, 500.0, W / 2, H / 2), R, t)
    m = out["mask"][0] > 0.5
    torch.testing.assert_close(out["coords"][2][m], torch.ones(int(m.sum())), atol=1e-5, rtol=0)


def test_input_validation(renderer):
    K, R, t = CAMERAS[0]
    with pytest.raises(KeyError, match="unknown obj_id"):
        renderer.render([99], torch.tensor(R)[None], torch.tensor(t)[None], torch.tensor(K), H, W)
    with pytest.raises(ValueError, match="rotation"):
        renderer.render([1], 2 * torch.tensor(R)[None], torch.tensor(t)[None], torch.tensor(K), H, W)
    with pytest.raises(ValueError, match="disagree"):
        renderer.render([1, 1], torch.tensor(R)[None], torch.tensor(t)[None], torch.tensor(K), H, W)


def test_canonical_symmetric_pose_renders_the_same_mask_and_symmetric_coordinates(renderer):
    """The box (id 7, centre c off the origin) is symmetric under 180 deg about z through c:
    x -> R_s x + t_s, R_s = diag(-1, -1, 1), t_s = c - R_s c. Its canonical symmetric pose
    renders the same silhouette, and at each pixel the normalized coordinates R_s^T x_n of the
    raw pose's x_n (the symmetric point; c - R_s c = t_s makes the offset vanish)."""
    from mrpe_dr.geometry import canonical_symmetric_pose

    c = np.array([0.01, -0.005, 0.002])
    R_s = np.diag([-1.0, -1.0, 1.0])
    sym_R = torch.tensor(np.stack([np.eye(3), R_s]))
    sym_t = torch.tensor(np.stack([np.zeros(3), c - R_s @ c]))
    K, R, t = CAMERAS[1]
    R, t = torch.tensor(R), torch.tensor(t, dtype=torch.float64)
    for R0 in (R, R @ sym_R[1]):  # one of the two members is not its own canonical pose
        R_c, t_c, idx = canonical_symmetric_pose(R0, t, sym_R, sym_t)
        raw = _render_one(renderer, 7, K, R0.numpy(), t.numpy())
        can = _render_one(renderer, 7, K, R_c.numpy(), t_c.numpy())
        m_raw, m_can = raw["mask"][0] > 0.5, can["mask"][0] > 0.5
        assert int(m_raw.sum()) > 500
        assert float((m_raw != m_can).float().mean()) < 0.002
        both = m_raw & m_can
        Rs = sym_R[int(idx)].float()
        expected = Rs.T @ raw["coords"][:, both]
        torch.testing.assert_close(can["coords"][:, both], expected, atol=2e-4, rtol=0)
    assert canonical_symmetric_pose(R, t, sym_R, sym_t)[2] != canonical_symmetric_pose(R @ sym_R[1], t, sym_R, sym_t)[2]
