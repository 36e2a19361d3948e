"""Rotations and the pinhole camera against scipy and closed forms."""

import jax
import numpy as np
from scipy.spatial.transform import Rotation

from transpose_jax import geometry

RNG = np.random.default_rng(0)
R_RANDOM = Rotation.random(64, random_state=0).as_matrix()
K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])


def test_quaternion_roundtrip_matches_scipy():
    q = np.asarray(geometry.matrix_to_quaternion(R_RANDOM))
    xyzw = Rotation.from_matrix(R_RANDOM).as_quat()
    ref = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    ref *= np.sign(ref[:, :1])
    np.testing.assert_allclose(q, ref, atol=1e-5)
    assert (q[:, 0] >= 0).all()
    np.testing.assert_allclose(geometry.quaternion_to_matrix(q), R_RANDOM, atol=1e-5)


def test_quaternion_near_180_degrees_is_stable():
    R = Rotation.from_rotvec([[np.pi - 1e-6, 0, 0], [0, 0, np.pi]]).as_matrix()
    q = geometry.matrix_to_quaternion(R)
    np.testing.assert_allclose(geometry.quaternion_to_matrix(q), R, atol=1e-5)


def test_rot6d_roundtrip_and_orthonormal_output():
    np.testing.assert_allclose(
        geometry.rot6d_to_matrix(geometry.matrix_to_rot6d(R_RANDOM)), R_RANDOM, atol=1e-5
    )
    M = np.asarray(jax.jit(geometry.rot6d_to_matrix)(RNG.normal(size=(32, 6))))
    eye = np.broadcast_to(np.eye(3), M.shape)
    np.testing.assert_allclose(M @ np.swapaxes(M, -1, -2), eye, atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(M), 1.0, atol=1e-5)


def test_project_backproject_roundtrip_and_principal_point():
    pts = RNG.uniform([-0.3, -0.3, 0.4], [0.3, 0.3, 2.0], size=(50, 3))
    uv = geometry.project(pts, K)
    np.testing.assert_allclose(geometry.backproject(uv, pts[:, 2], K), pts, atol=1e-5)
    np.testing.assert_allclose(geometry.project(np.array([0.0, 0.0, 1.0]), K), K[:2, 2], atol=1e-6)


def test_ray_rotation_turns_the_optical_axis_onto_the_ray():
    rays = RNG.uniform([-0.8, -0.6, 0.3], [0.8, 0.6, 1.5], size=(40, 3))
    R = np.asarray(geometry.ray_rotation(rays), np.float64)
    d = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    np.testing.assert_allclose(R[..., :, 2], d, atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
    # The smallest such rotation: about z × d by the angle between them (scipy's rotvec).
    axis = np.cross([0.0, 0.0, 1.0], d)
    angle = np.arccos(d[:, 2])
    rotvec = axis / np.linalg.norm(axis, axis=-1, keepdims=True) * angle[:, None]
    np.testing.assert_allclose(R, Rotation.from_rotvec(rotvec).as_matrix(), atol=1e-5)
    np.testing.assert_allclose(geometry.ray_rotation(np.array([0.0, 0.0, 2.0])), np.eye(3),
                               atol=1e-7)  # fmt: skip


def test_allocentric_rotation_is_the_pose_seen_by_a_camera_turned_to_the_object():
    t = RNG.uniform([-0.4, -0.3, 0.5], [0.4, 0.3, 1.5], size=(64, 3))
    R_allo = R_RANDOM
    R = np.asarray(geometry.allocentric_to_egocentric(R_allo, t), np.float64)
    turn = np.asarray(geometry.ray_rotation(t), np.float64)  # that camera's axes, as columns
    points = RNG.normal(size=(64, 10, 3)) * 0.05
    cam = points @ np.swapaxes(R, -1, -2) + t[:, None]  # x = R m + t
    turned = cam @ turn  # the same points in the turned camera's frame: turnᵀ x
    centre = np.stack([np.zeros(64), np.zeros(64), np.linalg.norm(t, axis=-1)], -1)
    # There the object sits on the optical axis with the allocentric rotation.
    np.testing.assert_allclose(turned, points @ np.swapaxes(R_allo, -1, -2) + centre[:, None],
                               atol=1e-5)  # fmt: skip


def test_project_and_backproject_with_a_skewed_camera():
    K_skew = np.array([[500.0, 3.0, 320.0], [0.0, 480.0, 240.0], [0.0, 0.0, 1.0]])
    pts = RNG.uniform([-0.3, -0.3, 0.4], [0.3, 0.3, 2.0], size=(20, 3))
    x, y, z = pts.T
    expected = np.stack([500 * x / z + 3 * y / z + 320, 480 * y / z + 240], -1)  # K @ p / z
    uv = np.asarray(geometry.project(pts, K_skew))
    np.testing.assert_allclose(uv, expected, rtol=1e-6)
    np.testing.assert_allclose(geometry.backproject(uv, z, K_skew), pts, atol=1e-5)
