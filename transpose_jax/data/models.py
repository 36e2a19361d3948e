"""Object models: mesh and point-file loading, uniform surface sampling, fixed-size point sets.

A dataset's ``models`` dict holds one row per class (class id = row index):

- ``names``: ``list[str]`` [C];
- ``points``: ``float32 [C, P, 3]`` in metres, the same P for every class (point files with
  different counts — YCB-Video's points.xyz has 2,620 points for one object and 2,621 for the
  others — are subsampled to a common P without repeating points);
- ``symmetric``: ``bool [C]`` (ADD-S instead of ADD, and the symmetric ShapeMatch loss);
- ``diameter``: ``float32 [C]`` metres (the 0.1·d accuracy threshold);
- ``meshes``: ``list[tuple[vertices float32 [V, 3] m, faces int32 [F, 3]] | None]`` [C], the
  surfaces that :func:`transpose_jax.data.pipeline.model_arrays` samples points from (None where
  the dataset ships only points).
"""

from __future__ import annotations

import pathlib
from collections.abc import Sequence

import numpy as np
import trimesh
from scipy.spatial import ConvexHull, QhullError
from scipy.spatial.distance import cdist

from transpose_jax.data.io import DatasetError, PathLike

Mesh = tuple[np.ndarray, np.ndarray]


def _check_finite(points: np.ndarray, path: pathlib.Path, what: str) -> None:
    """Refuse a ``nan`` or ``inf`` coordinate in ``points [N, 3]`` read from ``path``."""
    bad = np.flatnonzero(~np.isfinite(points).all(axis=1))
    if bad.size:
        raise DatasetError(
            f"{path}: {bad.size} of {len(points)} {what} have non-finite coordinates, first "
            f"row {bad[0]} (0-based) = {points[bad[0]].tolist()}"
        )


#: Farthest a model may lie from its origin, in its own sizes: beyond, float32 coordinates step
#: by more than 0.1 % of the model (6e-8 of the distance).
MAX_ORIGIN_DISTANCE = 1e4


def load_mesh(path: PathLike, *, scale: float = 1.0) -> Mesh:
    """Read a triangle mesh (PLY/OBJ/STL) as ``(vertices float32 [V, 3], faces int32 [F, 3])``.

    Args:
      path: the mesh file.
      scale: multiplies the vertices (BOP models are in millimetres: pass 0.001 for metres).
    Raises:
      DatasetError: the file is missing, unreadable, has a non-finite vertex, holds no
        triangles of non-zero area, or lies farther from its origin than
        :data:`MAX_ORIGIN_DISTANCE` times its size.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: model file not found")
    try:
        mesh = trimesh.load(path, process=False, force="mesh", skip_materials=True)
    except Exception as e:  # trimesh raises many types for corrupt files
        raise DatasetError(f"{path}: cannot read the model ({type(e).__name__}: {e})") from None
    vertices = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise DatasetError(f"{path}: model has no triangle faces")
    if faces.min() < 0 or faces.max() >= len(vertices):
        named = int(faces.max() if faces.max() >= len(vertices) else faces.min())
        raise DatasetError(
            f"{path}: a face names vertex {named}, but the model has {len(vertices)} vertices "
            f"(0 to {len(vertices) - 1})"
        )
    _check_finite(vertices, path, "model vertices")
    tri = vertices[faces]
    if not np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=-1).any():
        raise DatasetError(f"{path}: every triangle of the model has zero area")
    used = vertices[np.unique(faces)]
    extent, reach = float((used.max(0) - used.min(0)).max()), float(np.abs(used).max())
    if reach > MAX_ORIGIN_DISTANCE * extent:
        step = float(np.spacing(np.float32(reach)))
        raise DatasetError(
            f"{path}: the model lies up to {reach:.4g} (its units) from its origin but spans "
            f"{extent:.4g}: in float32, which the pipeline computes in, its coordinates keep "
            f"steps of {step:.3g}, {step / extent:.2%} of its size; move the model's origin near "
            "it (georeferenced coordinates, say), its poses then refer to that frame"
        )
    return (vertices * scale).astype(np.float32), faces.astype(np.int32)


def read_points(path: PathLike) -> np.ndarray:
    """Read a whitespace-separated ``x y z`` point file (YCB-Video ``points.xyz``) -> ``[N, 3]``.

    Raises:
      DatasetError: the file is missing, malformed, not three columns, empty, or holds a
        non-finite coordinate (``nan`` / ``inf``, which ``np.loadtxt`` reads as numbers).
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: point file not found")
    try:
        points = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise DatasetError(f"{path}: malformed point file ({e})") from None
    if points.shape[1] != 3 or len(points) == 0:
        raise DatasetError(f"{path}: point file has shape {points.shape}, expected [N, 3]")
    _check_finite(points, path, "points")
    return points.astype(np.float32)


def sample_surface(mesh: Mesh, num_points: int, seed: int | Sequence[int]) -> np.ndarray:
    """Points drawn uniformly from a mesh surface, deterministically from ``seed``.

    Triangles are picked with probability proportional to their area, then a point is drawn
    uniformly inside each with the square-root barycentric map (Osada et al. 2002):
    ``p = (1 − √r1) a + √r1 (1 − r2) b + √r1 r2 c``.

    Returns:
      ``float32 [num_points, 3]`` in the mesh's units.
    """
    vertices, faces = mesh
    tri = vertices[faces].astype(np.float64)  # [F, 3, 3]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=-1)
    if not area.sum() > 0:
        raise DatasetError("cannot sample a mesh whose triangles all have zero area")
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(faces), size=num_points, p=area / area.sum())
    r1 = np.sqrt(rng.random(num_points))[:, None]
    r2 = rng.random(num_points)[:, None]
    a, b, c = tri[idx, 0], tri[idx, 1], tri[idx, 2]
    return ((1 - r1) * a + r1 * (1 - r2) * b + r1 * r2 * c).astype(np.float32)


def subsample_points(points: np.ndarray, num_points: int, seed: int | Sequence[int]) -> np.ndarray:
    """``num_points`` of ``points [N, 3]`` in a deterministic random order.

    With ``num_points <= N`` no point repeats (a uniform random subset of a uniform surface sample
    is again uniform); with more, every point appears before any appears twice.
    """
    rng = np.random.default_rng(seed)
    reps = -(-num_points // len(points))
    order = np.concatenate([rng.permutation(len(points)) for _ in range(reps)])
    return np.asarray(points, dtype=np.float32)[order[:num_points]]


def hull_points(points: np.ndarray) -> np.ndarray:
    """The vertices of the convex hull of ``points [N, 3]`` (float64), which bound every extreme
    of the set (its diameter, its projected extent); all of ``points`` for a flat or tiny set."""
    points = np.asarray(points, dtype=np.float64)
    try:
        return points[ConvexHull(points).vertices]
    except (QhullError, ValueError):
        return points


def diameter(points: np.ndarray) -> float:
    """Largest distance between two of ``points [N, 3]`` (exact, over the convex hull vertices;
    in blocks of 1,024 rows, so a hull of many vertices stays within memory), same unit."""
    hull = hull_points(points)
    if not len(hull):
        return 0.0
    return float(max(cdist(hull[i : i + 1024], hull).max() for i in range(0, len(hull), 1024)))


def make_models(
    names: Sequence[str],
    *,
    point_sets: Sequence[np.ndarray | None],
    meshes: Sequence[Mesh | None],
    symmetric: Sequence[bool],
    diameters: Sequence[float],
    num_points: int | None,
    seed: int = 0,
) -> dict:
    """Assemble a ``models`` dict (see the module docstring) with a common point count P.

    Class ``c`` gets points sampled from ``meshes[c]`` when given, else a subset of
    ``point_sets[c]``; ``num_points=None`` takes P = the smallest point-set size (points only),
    so no point repeats. All inputs are in metres.
    """
    count = len(names)
    if not (len(point_sets) == len(meshes) == len(symmetric) == len(diameters) == count):
        raise ValueError(
            "make_models: names, point_sets, meshes, symmetric, diameters differ in length"
        )
    if num_points is None:
        sizes = [len(p) for p in point_sets if p is not None]
        if len(sizes) != count:
            raise ValueError("make_models: num_points=None needs a point set for every class")
        num_points = min(sizes) if sizes else 0
    rows = []
    for c in range(count):
        if meshes[c] is not None:
            rows.append(sample_surface(meshes[c], num_points, (seed, c)))
        elif point_sets[c] is not None:
            rows.append(subsample_points(point_sets[c], num_points, (seed, c)))
        else:
            raise ValueError(f"make_models: class {names[c]!r} has neither a mesh nor points")
    return dict(
        names=list(names),
        points=np.stack(rows) if rows else np.zeros((0, num_points, 3), np.float32),
        symmetric=np.asarray(symmetric, dtype=bool).reshape(count),
        diameter=np.asarray(diameters, dtype=np.float32).reshape(count),
        meshes=list(meshes),
    )
