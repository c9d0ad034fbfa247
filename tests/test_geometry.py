"""Geometry and sign conventions, with known answers (no rendering)."""
import numpy as np
import pytest

from gen.core import geometry as geo
from gen.core import pattern as pat


def test_look_at_is_a_right_handed_opencv_frame():
    T = geo.look_at([0, -1, 1], [0, 0, 0])
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    # z looks at the target, x points to world +x (right), y (down in the image) has -z world
    assert np.allclose(R[:, 2], np.array([0, 1, -1]) / np.sqrt(2))
    assert np.allclose(R[:, 0], [1, 0, 0])
    assert R[2, 1] < 0


def test_rotvec_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        r = rng.uniform(-1.5, 1.5, 3)
        assert np.allclose(geo.R_to_rotvec(geo.rotvec_to_R(r)), r, atol=1e-10)


@pytest.mark.parametrize("offset", [[0.01, -0.02], [0.003, 0.004, -0.005], [0.01, 0.0, 0.02, 0.01, -0.02, 0.03]])
def test_offset_sign_and_correction(offset):
    T_true = geo.invert_T(geo.look_at([0.3, -0.5, 0.8], [0, 0, 0])) @ geo.look_at([0, -0.55, 0.85], [0, 0, 0])
    T_b = geo.apply_offset(T_true, offset)
    n = len(offset)
    # believed projector centre = true centre + offset (camera frame)
    assert np.allclose(geo.proj_center_in_cam(T_b) - geo.proj_center_in_cam(T_true), (list(offset) + [0] * 3)[:3])
    err = geo.extrinsic_error(T_b, T_true)
    assert np.allclose(err[:n], offset, atol=1e-12) and np.allclose(err[n:], 0, atol=1e-12)
    # label = -offset; believed ⊕ label = true, exactly
    assert np.allclose(geo.apply_correction(T_b, -np.asarray(offset)), T_true, atol=1e-12)


def test_highlight_moves_opposite_to_the_offset(small_spec):
    """Believed projector moved +x (camera frame) -> the real highlight lands to the
    camera's left, by about dx * f / Z px (parallel rays shifted by -dx)."""
    s = small_spec
    c0 = pat.highlight_corners_px(s, s.projector.T).mean(axis=0)
    assert np.allclose(pat.highlight_corners_px(s, s.projector.T), pat.tag_corners_px(s), atol=1e-9)
    dx = 0.01
    c1 = pat.highlight_corners_px(s, geo.apply_offset(s.projector.T, [dx, 0.0])).mean(axis=0)
    Z = s.T_cam_from_tag[2, 3]
    assert c1[0] < c0[0]
    # the table is tilted to the camera, so only the order of magnitude is the rule of thumb
    assert 0.5 < (c0[0] - c1[0]) / (dx * s.camera.fx / Z) < 1.5


def test_pattern_is_antialiased_with_exact_area():
    # a 10 x 10 px square whose edges sit on pixel boundaries covers exactly 100 px
    uv = np.array([[9.5, 9.5], [19.5, 9.5], [19.5, 19.5], [9.5, 19.5]])
    cov = pat.rasterize_polygon(uv, 40, 30)
    assert cov.sum() == pytest.approx(100.0, abs=0.5)
    assert cov[10:20, 10:20].min() > 0.99 and cov[9, 10] < 0.01
    # shifted by a quarter pixel: the edge pixels are a quarter covered
    cov = pat.rasterize_polygon(uv + [0.25, 0.0], 40, 30)
    assert cov[15, 10] == pytest.approx(0.75, abs=1 / pat.SS)
    assert cov[15, 20] == pytest.approx(0.25, abs=1 / pat.SS)


def test_projector_response():
    from gen.core.spec import ProjectorSpec

    p = ProjectorSpec(black_level=0.1, gamma=2.0)
    e = pat.projector_emission(p, np.array([[[0.0, 0.5, 1.0]]]))
    assert np.allclose(e, [[[0.1, 0.1 + 0.9 * 0.25, 1.0]]])


def test_tag_pose_on_plane_takes_the_depth_from_the_plane(small_spec):
    """Corners of the tag drawn 0.1 % smaller than it is (an edge fit biased inwards).
    Shrinking the tag about its centre gives the image of the full tag at t / 0.999, so
    from the corners alone (IPPE) it sits exactly 0.1 % farther along its ray. On the
    plane it lies on, its pose is the true one. A plane offset by δd along its normal
    moves the tag along the ray through its centre by δd / (n · r̂). The normal's sign does
    not matter."""
    from gen.core.detect import tag_pose_from_corners, tag_pose_on_plane

    s = small_spec
    T, K, size = s.T_cam_from_tag, s.camera.K, s.tag.size_m
    k = 1 - 1e-3
    px = geo.project(K, geo.square_corners(size * k) @ T[:3, :3].T + T[:3, 3])
    t = T[:3, 3]
    assert np.allclose(tag_pose_from_corners(px, K, size)[:3, 3], t / k, atol=1e-7)
    n, d = T[:3, 2], float(T[:3, 2] @ t)
    Tp = tag_pose_on_plane(px, K, size, (n, d))
    assert np.allclose(Tp, T, atol=1e-9)
    r = t / np.linalg.norm(t)
    dd = 5e-4
    assert np.allclose(tag_pose_on_plane(px, K, size, (n, d + dd))[:3, 3], t + r * dd / float(n @ r), atol=1e-9)
    assert np.allclose(tag_pose_on_plane(px, K, size, (-2 * n, -2 * d)), Tp, atol=1e-12)
    with pytest.raises(ValueError, match="plane_cam"):
        tag_pose_on_plane(px, K, size, (np.zeros(3), d))
