"""Ray-cast rendering of posed meshes over a ground plane: exact metric depth and masks, no OpenGL.

One ray per pixel through the pixel centre (OpenCV pinhole, the centre of the top-left pixel at
(0, 0)): the ray of pixel (u, v) is ``x(s) = s · K⁻¹ [u, v, 1]ᵀ``, so the ray parameter s of a hit
IS its depth z along the optical axis. Every mesh keeps one Embree BVH (trimesh's
``RayMeshIntersector`` on the ``embreex`` backend, first hit only) built once in its model frame;
an object posed as ``x_cam = R x_model + t`` is rendered by casting the rays, mapped into its model
frame (origin −Rᵀt, directions Rᵀd), only over the pixels of its projected convex hull. This avoids
rebuilding a scene BVH per frame (≈ 20–30 ms per 16k-face mesh here) and yields each object's full
silhouette (the object alone) and its model-frame hit points (for texturing) in the same pass; the
visible masks come from a z-buffer over the objects and the analytic plane. Embree only selects the
triangle (float32); the hit distance is recomputed in float64 against that triangle's plane.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import numpy as np
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

from transpose_jax.data.models import hull_points


def _corner_normals(mesh: trimesh.Trimesh, crease_degrees: float) -> np.ndarray:
    """Per-face-corner normals [F, 3, 3]: the area-weighted mean of the normals of the faces around
    the corner's vertex within `crease_degrees` of the face (smooth inside, sharp at creases)."""
    faces = np.asarray(mesh.faces)
    fn = np.asarray(mesh.face_normals, np.float64)
    area = np.asarray(mesh.area_faces, np.float64)
    vert = faces.ravel()  # corner c = 3 f + j
    face_of = np.repeat(np.arange(len(faces)), 3)
    order = np.argsort(vert, kind="stable")
    sv = vert[order]
    starts = np.flatnonzero(np.r_[True, sv[1:] != sv[:-1]])
    sizes = np.diff(np.r_[starts, len(sv)])
    group = np.repeat(np.arange(len(starts)), sizes)  # vertex group of each sorted corner
    count = sizes[group]
    corner = np.repeat(order, count)  # every (corner, face around its vertex) pair
    offset = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    partner = face_of[order[np.repeat(starts[group], count) + offset]]
    cos = np.einsum("nk,nk->n", fn[face_of[corner]], fn[partner])
    weight = np.where(cos >= np.cos(np.radians(crease_degrees)), area[partner], 0.0)
    normals = np.stack(
        [np.bincount(corner, weight * fn[partner, k], minlength=len(vert)) for k in range(3)], 1
    )
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.where(length > 0, normals / np.maximum(length, 1e-300), fn[face_of])
    return normals.reshape(len(faces), 3, 3)


class RayCaster:
    """One mesh with its Embree BVH, cast against in its own (model) frame.

    Args:
      mesh: trimesh.Trimesh in metres (any frame; poses are applied to the rays).
      crease_degrees: faces meeting at a larger angle keep a sharp edge in the shading normals.
    """

    def __init__(self, mesh: trimesh.Trimesh, *, crease_degrees: float = 35.0) -> None:
        self.mesh = mesh
        self._intersector = RayMeshIntersector(mesh)
        self._intersector.intersects_first(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]))
        self._triangles = np.asarray(mesh.triangles, np.float64)
        self._face_normals = np.asarray(mesh.face_normals, np.float64)
        self._corner_normals = _corner_normals(mesh, crease_degrees)
        self.hull_vertices = hull_points(mesh.vertices)  # all of a flat model's vertices

    def cast(self, origin: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First hits of rays ``origin + s · directions`` (model frame, directions not normalised).

        Args:
          origin: float[3].
          directions: float[N, 3].
        Returns:
          (tri int64[N], −1 on a miss; s float64[N], the ray parameter of the hit, inf on a miss).
        """
        directions = np.asarray(directions, np.float64)
        origins = np.broadcast_to(np.asarray(origin, np.float64), directions.shape)
        tri = np.asarray(self._intersector.intersects_first(origins, directions), np.int64)
        s = np.full(len(directions), np.inf)
        hit = np.flatnonzero(tri >= 0)
        n = self._face_normals[tri[hit]]
        num = np.einsum("nk,nk->n", self._triangles[tri[hit], 0] - origin, n)
        den = np.einsum("nk,nk->n", directions[hit], n)
        with np.errstate(divide="ignore", invalid="ignore"):
            s_hit = num / den
        ok = np.isfinite(s_hit) & (s_hit > 0)
        s[hit[ok]] = s_hit[ok]
        tri[hit[~ok]] = -1
        return tri, s

    def normals(self, tri: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Unit shading normals [N, 3] at model-frame points [N, 3] on faces `tri` [N] (barycentric
        interpolation of the corner normals)."""
        a, b, c = (self._triangles[tri, k] for k in range(3))
        v0, v1, v2 = b - a, c - a, points - a
        dot = functools.partial(np.einsum, "nk,nk->n")
        d00, d01, d11, d20, d21 = dot(v0, v0), dot(v0, v1), dot(v1, v1), dot(v2, v0), dot(v2, v1)
        den = d00 * d11 - d01 * d01
        den = np.where(np.abs(den) > 0, den, 1.0)
        w1 = np.clip((d11 * d20 - d01 * d21) / den, 0.0, 1.0)
        w2 = np.clip((d00 * d21 - d01 * d20) / den, 0.0, 1.0)
        w0 = np.clip(1.0 - w1 - w2, 0.0, 1.0)
        cn = self._corner_normals[tri]
        n = w0[:, None] * cn[:, 0] + w1[:, None] * cn[:, 1] + w2[:, None] * cn[:, 2]
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


@dataclasses.dataclass(frozen=True)
class Plane:
    """An infinite plane in the camera frame.

    Attributes:
      normal: float[3] unit normal, pointing to the camera's side.
      point: float[3] a point of the plane (m).
      axes: float[2, 3] orthonormal in-plane directions (texture coordinates).
    """

    normal: np.ndarray
    point: np.ndarray
    axes: np.ndarray


@dataclasses.dataclass(frozen=True)
class ObjectHits:
    """One posed object rendered alone.

    Attributes:
      box: (x0, y0, x1, y1) pixel range rendered, end-exclusive; may extend past the image (up to
        `margin` × the image size on each side) so that silhouettes cut by the border are complete.
      silhouette: bool[y1 − y0, x1 − x0], the full (unoccluded) mask over `box`.
      pixels: int64[n] flat indices (v · W + u) of the silhouette pixels inside the image.
      depth: float64[n] their depth z (m).
      tri: int64[n] hit faces.
      points: float64[n, 3] hit points in the model frame (m).
    """

    box: tuple[int, int, int, int]
    silhouette: np.ndarray
    pixels: np.ndarray
    depth: np.ndarray
    tri: np.ndarray
    points: np.ndarray


@dataclasses.dataclass(frozen=True)
class SceneRender:
    """The composed scene.

    Attributes:
      depth: float64[H, W] depth z (m) of the nearest surface, 0 where a ray hits nothing.
      owner: int32[H, W] index of the object seen, −1 for the plane, −2 for nothing.
      objects: one ObjectHits per object, in input order.
      rays: float64[H·W, 3] the pixel rays K⁻¹ [u, v, 1]ᵀ (z = 1), row-major; read-only.
    """

    depth: np.ndarray
    owner: np.ndarray
    objects: list[ObjectHits]
    rays: np.ndarray


def plane_depth(plane: Plane, rays: np.ndarray) -> np.ndarray:
    """Ray parameter (= depth for z = 1 rays) float64[N] where rays [N, 3] from the camera centre
    meet the plane, inf where they do not (parallel, or the plane behind the camera)."""
    n = np.asarray(plane.normal, np.float64)
    den = np.einsum("nk,k->n", rays, n)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = float(n @ plane.point) / den
    return np.where(np.isfinite(s) & (s > 0), s, np.inf)


def plane_coords(plane: Plane, points: np.ndarray) -> np.ndarray:
    """In-plane coordinates [N, 2] (m, along ``plane.axes``, from ``plane.point``) of [N, 3]."""
    return np.einsum("nk,jk->nj", np.asarray(points) - plane.point, plane.axes)


def pixel_rays(K: np.ndarray, us: np.ndarray, vs: np.ndarray) -> np.ndarray:
    """Camera-frame ray directions ``K⁻¹ [u, v, 1]ᵀ`` [len(vs) · len(us), 3] (row-major over v, u),
    with z = 1 so that the ray parameter equals the depth."""
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3) or not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"K must be a 3×3 pinhole matrix with last row [0, 0, 1], got {K!r}")
    uu, vv = np.meshgrid(np.asarray(us, np.float64), np.asarray(vs, np.float64))
    y = (vv.ravel() - K[1, 2]) / K[1, 1]
    x = (uu.ravel() - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x, y, np.ones_like(x)], axis=1)


@functools.lru_cache(maxsize=8)
def _image_rays(K: tuple[float, ...], H: int, W: int) -> np.ndarray:
    rays = pixel_rays(np.asarray(K).reshape(3, 3), np.arange(W), np.arange(H))
    rays.flags.writeable = False
    return rays


def projected_box(
    caster: RayCaster,
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    image_hw: tuple[int, int],
    margin: float,
) -> tuple[int, int, int, int]:
    """Pixel range (x0, y0, x1, y1), end-exclusive, covering the projection of the posed mesh's
    convex hull (pose ``R [3, 3]``, ``t [3]`` m; ``K [3, 3]`` of the ``image_hw`` image), clipped
    to the image grown by `margin` × its size on each side (may be empty)."""
    x = np.einsum("nk,jk->nj", caster.hull_vertices, R) + np.asarray(t)
    if x[:, 2].min() <= 1e-3:
        raise ValueError(
            f"object at t = {np.asarray(t).tolist()} m reaches behind the camera (min z "
            f"{x[:, 2].min():.4f} m); every vertex must have z > 1 mm"
        )
    uv = x[:, :2] / x[:, 2:] * np.diag(K)[:2] + K[:2, 2]
    uv[:, 0] += K[0, 1] * x[:, 1] / x[:, 2]
    H, W = image_hw
    lo = np.floor(uv.min(axis=0)).astype(int)
    hi = np.ceil(uv.max(axis=0)).astype(int) + 1
    x0, y0 = max(int(lo[0]), -int(margin * W)), max(int(lo[1]), -int(margin * H))
    x1, y1 = min(int(hi[0]), W + int(margin * W)), min(int(hi[1]), H + int(margin * H))
    return x0, y0, max(x0, x1), max(y0, y1)


def render_object(
    caster: RayCaster,
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    image_hw: tuple[int, int],
    *,
    margin: float = 0.5,
) -> ObjectHits:
    """Render one mesh posed as ``x_cam = R x_model + t`` (R [3, 3], t [3] m) alone.

    Returns:
      ObjectHits over the projected hull's pixel box (see there).
    """
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    H, W = image_hw
    x0, y0, x1, y1 = projected_box(caster, R, t, K, image_hw, margin)
    rays = pixel_rays(K, np.arange(x0, x1), np.arange(y0, y1))
    origin = -R.T @ t
    directions = np.einsum("nk,kj->nj", rays, R)  # rows Rᵀ d (einsum: no BLAS threads on N × 3)
    tri, s = caster.cast(origin, directions)
    silhouette = (tri >= 0).reshape(y1 - y0, x1 - x0)
    vv, uu = np.divmod(np.arange(len(rays)), max(x1 - x0, 1))
    uu, vv = uu + x0, vv + y0
    keep = (tri >= 0) & (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
    points = origin + s[keep, None] * directions[keep]
    return ObjectHits(
        box=(x0, y0, x1, y1),
        silhouette=silhouette,
        pixels=(vv[keep] * W + uu[keep]),
        depth=s[keep],
        tri=tri[keep],
        points=points,
    )


def render_scene(
    K: np.ndarray,
    image_hw: tuple[int, int],
    objects: Sequence[tuple[RayCaster, np.ndarray, np.ndarray]],
    plane: Plane | None = None,
    *,
    margin: float = 0.5,
) -> SceneRender:
    """Render posed meshes (caster, R, t) over an optional plane; nearest surface wins per pixel
    (ties go to the earlier object).

    Args:
      K: float[3, 3] intrinsics.
      image_hw: (H, W).
      objects: sequence of (RayCaster, R [3, 3], t [3] m).
      plane: the ground / background plane, or None.
      margin: silhouettes are rendered up to this fraction of the image size beyond each border.
    Returns:
      SceneRender.
    """
    H, W = image_hw
    zbuf = np.full(H * W, np.inf)
    owner = np.full(H * W, -2, np.int32)
    rays = _image_rays(tuple(np.asarray(K, np.float64).ravel()), H, W)
    if plane is not None:
        s = plane_depth(plane, rays)
        ok = np.isfinite(s)
        zbuf[ok] = s[ok]
        owner[ok] = -1
    hits = []
    for k, (caster, R, t) in enumerate(objects):
        h = render_object(caster, R, t, K, image_hw, margin=margin)
        closer = h.depth < zbuf[h.pixels]
        zbuf[h.pixels[closer]] = h.depth[closer]
        owner[h.pixels[closer]] = k
        hits.append(h)
    depth = np.where(np.isfinite(zbuf), zbuf, 0.0).reshape(H, W)
    return SceneRender(depth, owner.reshape(H, W), hits, rays)
