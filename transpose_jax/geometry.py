"""Rotations (6D, quaternion, matrix) and the pinhole camera.

Conventions (DESIGN.md): a pose maps model points to the camera as ``x_cam = R @ x_model + t``
(metres); ``K`` is the OpenCV intrinsic matrix, pixel ``(u, v)`` with u to the right, v down and the
centre of the top-left pixel at (0, 0). Quaternions are ``(w, x, y, z)`` with ``w >= 0``. Every
function batches over leading axes and is jit- and vmap-safe.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax.typing import ArrayLike

_EPS = 1e-8


def _normalize(v: jnp.ndarray) -> jnp.ndarray:
    return v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), _EPS)


def rot6d_to_matrix(x: ArrayLike) -> jnp.ndarray:
    """Continuous 6D rotation (Zhou et al. 2019) to a rotation matrix.

    Args:
      x: ``[..., 6]``, the first two rows of R (unnormalised).
    Returns:
      ``[..., 3, 3]`` rotation matrix; rows are Gram–Schmidt of ``x[..., :3]``, ``x[..., 3:]`` and
      their cross product (the pytorch3d convention).
    """
    x = jnp.asarray(x)
    a1, a2 = x[..., :3], x[..., 3:6]
    b1 = _normalize(a1)
    b2 = _normalize(a2 - jnp.sum(b1 * a2, axis=-1, keepdims=True) * b1)
    b3 = jnp.cross(b1, b2)
    return jnp.stack([b1, b2, b3], axis=-2)


def matrix_to_rot6d(R: ArrayLike) -> jnp.ndarray:
    """Rotation matrix ``[..., 3, 3]`` to its 6D form ``[..., 6]`` (the first two rows)."""
    R = jnp.asarray(R)
    return R[..., :2, :].reshape(*R.shape[:-2], 6)


def quaternion_to_matrix(q: ArrayLike) -> jnp.ndarray:
    """Unit quaternion ``(w, x, y, z)`` ``[..., 4]`` (normalised here) to ``[..., 3, 3]``."""
    q = _normalize(jnp.asarray(q))
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def matrix_to_quaternion(R: ArrayLike) -> jnp.ndarray:
    """Rotation matrix ``[..., 3, 3]`` to a unit quaternion ``(w, x, y, z)`` with ``w >= 0``.

    Uses the numerically stable branch (Shepperd's method): of the four candidates built from the
    largest of ``1 + tr``, ``1 + 2 R_ii - tr`` the best-conditioned one is selected per element.
    """
    m = jnp.asarray(R)
    r00, r01, r02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    r10, r11, r12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    r20, r21, r22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    tr = r00 + r11 + r22
    d = jnp.stack([1 + tr, 1 + 2 * r00 - tr, 1 + 2 * r11 - tr, 1 + 2 * r22 - tr], axis=-1)
    s = jnp.sqrt(jnp.maximum(d, _EPS))  # 2 * |dominant component|
    s0, s1, s2, s3 = s[..., 0], s[..., 1], s[..., 2], s[..., 3]
    # One candidate per dominant component; every entry is the 4x-scaled off-diagonal term / s.
    q0 = jnp.stack([s0 * s0, r21 - r12, r02 - r20, r10 - r01], axis=-1) / (2 * s0[..., None])
    q1 = jnp.stack([r21 - r12, s1 * s1, r01 + r10, r02 + r20], axis=-1) / (2 * s1[..., None])
    q2 = jnp.stack([r02 - r20, r01 + r10, s2 * s2, r12 + r21], axis=-1) / (2 * s2[..., None])
    q3 = jnp.stack([r10 - r01, r02 + r20, r12 + r21, s3 * s3], axis=-1) / (2 * s3[..., None])
    cands = jnp.stack([q0, q1, q2, q3], axis=-2)
    best = jnp.argmax(d, axis=-1)
    q = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = _normalize(q)
    return jnp.where(q[..., :1] < 0, -q, q)


def project(points: ArrayLike, K: ArrayLike) -> jnp.ndarray:
    """Pinhole projection of camera-frame points.

    Args:
      points: ``[..., 3]`` in the camera frame (metres, z > 0 in front of the camera).
      K: ``[3, 3]`` intrinsics, or ``[..., 3, 3]`` whose leading axes broadcast against all of
        ``points.shape[:-1]``: for points ``[B, N, 3]`` with one K per image pass ``K[:, None]``
        (``[B, 1, 3, 3]``); ``[B, 3, 3]`` would pair image b's K with point b.
    Returns:
      ``[..., 2]`` pixel coordinates ``u = (fx x + s y) / z + cx``, ``v = fy y / z + cy``
      (``s = K[0, 1]``, the skew).
    """
    points, K = jnp.asarray(points), jnp.asarray(K)
    z = points[..., 2]
    z = jnp.where(jnp.abs(z) < _EPS, _EPS, z)
    u = K[..., 0, 0] * points[..., 0] / z + K[..., 0, 1] * points[..., 1] / z + K[..., 0, 2]
    v = K[..., 1, 1] * points[..., 1] / z + K[..., 1, 2]
    return jnp.stack([u, v], axis=-1)


def backproject(uv: ArrayLike, z: ArrayLike, K: ArrayLike) -> jnp.ndarray:
    """Inverse of :func:`project` for a known depth (paper eq. 11–12).

    Args:
      uv: ``[..., 2]`` pixel coordinates.
      z: ``[...]`` depth along the optical axis (metres).
      K: ``[3, 3]`` intrinsics, or ``[..., 3, 3]`` whose leading axes broadcast against
        ``uv.shape[:-1]``, as in :func:`project` (``K[:, None]`` for ``[B, N, 2]`` pixels).
    Returns:
      ``[..., 3]`` camera-frame point ``(x, y, z)``: ``y = z (v - cy) / fy``,
      ``x = (z (u - cx) - s y) / fx`` (``s = K[0, 1]``; ``z (u - cx) / fx`` without skew).
    """
    uv, z, K = jnp.asarray(uv), jnp.asarray(z), jnp.asarray(K)
    y = z * (uv[..., 1] - K[..., 1, 2]) / K[..., 1, 1]
    x = (z * (uv[..., 0] - K[..., 0, 2]) - K[..., 0, 1] * y) / K[..., 0, 0]
    return jnp.stack([x, y, z], axis=-1)


def ray_rotation(direction: ArrayLike) -> jnp.ndarray:
    """The smallest rotation taking the optical axis ``(0, 0, 1)`` onto a viewing ray.

    Args:
      direction: ``[..., 3]`` ray directions in the camera frame (any length, ``z > 0``).
    Returns:
      ``[..., 3, 3]``: Rodrigues' rotation about ``ẑ × d̂`` by the angle between them,
      ``I + [v]× + [v]×² / (1 + c)`` with ``v = ẑ × d̂``, ``c = ẑ · d̂``; its columns are the
      axes of a camera turned to look along the ray (the third is ``d̂``).
    """
    d = _normalize(jnp.asarray(direction))
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    k = 1.0 / jnp.maximum(1.0 + z, _EPS)
    rows = [
        [1 - x * x * k, -x * y * k, x],
        [-x * y * k, 1 - y * y * k, y],
        [-x, -y, z],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def allocentric_to_egocentric(R_allo: ArrayLike, direction: ArrayLike) -> jnp.ndarray:
    """Camera-frame rotation from an allocentric one (Kundu et al. 2018, 3D-RCNN; GDR-Net).

    An object's image patch shows its rotation relative to the ray it is seen along (the
    allocentric rotation): the same patch at the image's edge and at its centre means different
    camera-frame rotations. With ``Rᵣ = ray_rotation(d)``, ``R = Rᵣ · R_allo``.

    Args:
      R_allo: ``[..., 3, 3]`` rotation in the frame of a camera looking along the ray.
      direction: ``[..., 3]`` the ray through the object's centre, in the camera frame.
    Returns:
      ``[..., 3, 3]`` the rotation of ``x_cam = R @ x_model + t``.
    """
    return ray_rotation(direction) @ jnp.asarray(R_allo)
