"""A user's own object models for the synthetic generator: a BOP ``models/`` folder.

The folder is what a BOP dataset ships (and what a user exports from CAD or a scanner)::

    models/models_info.json        {"<obj_id>": {"diameter": mm, "symmetries_*": ...}}
    models/obj_XXXXXX.ply          one mesh per obj_id, millimetres, in the object's own frame
    models/classes.json            optional {"<obj_id>": name} (or beside models/; default
                                   obj_XXXXXX)

Each PLY is rendered with its own colours: a texture image (``comment TextureFile NAME`` in the
PLY header, NAME relative to the PLY, with per-vertex ``texture_u`` / ``texture_v`` or per-corner
``texcoord``), else per-vertex colours, else per-face colours, interpolated at every ray hit from
the hit triangle's barycentric coordinates (a texture bilinearly, repeating as OpenGL does). A PLY
with none of them, or whose texture file is missing and that has no colours, renders in a uniform
grey (warned about: the rotation of such an object is visible in its shape and shading only).

The models keep their frames: poses of the generated dataset are those of the user's models, as
the trained network's will be. The generator copies the folder's files into the dataset's
``models/`` unchanged (texture files at their paths relative to the folder), so its
models_info.json (diameters, symmetries) is the user's. For rendering, resting poses and shading
the mesh's vertices are merged by position (a UV-mapped mesh has its vertices split along the
texture seams, which would leave it open and shade the seams as creases) and vertices no face
uses are dropped; the faces and the frame stay as they are.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import pathlib

import cv2
import numpy as np
import trimesh
from trimesh.exchange.ply import load_ply

from transpose_jax.data import bop, meshes
from transpose_jax.data.io import DatasetError, PathLike
from transpose_jax.data.models import load_mesh

log = logging.getLogger(__name__)

#: The albedo (sRGB in [0, 1]) of a model that has no colours of its own.
GREY = (0.6, 0.6, 0.6)


@dataclasses.dataclass(frozen=True, eq=False)
class MeshTexture:
    """A mesh's own colours, looked up at ray hits by hit triangle and barycentric coordinates.

    Attributes:
      triangles: float64[F, 3, 3] the mesh's triangles (model frame, m).
      corner_colours: float32[F, 3, 3] sRGB in [0, 1] at each triangle corner, or None.
      corner_uv: float32[F, 3, 2] texture coordinates at each corner (OpenGL: v up), or None.
      image: uint8[h, w, 3] sRGB texture (with ``corner_uv``), or None.
    """

    triangles: np.ndarray
    corner_colours: np.ndarray | None = None
    corner_uv: np.ndarray | None = None
    image: np.ndarray | None = None

    def albedo(self, points: np.ndarray, look: meshes.InstanceLook, tri: np.ndarray) -> np.ndarray:
        """Linear-RGB albedo float32[N, 3] in [0, 1] at model points [N, 3] (m) on faces tri [N].

        The instance look's hue, saturation and value changes apply (``textures="instance"``);
        its pattern seed and amount have no pattern to act on.
        """
        tri = np.asarray(tri, np.int64)
        bary = trimesh.triangles.points_to_barycentric(self.triangles[tri], points)
        bary = np.clip(np.nan_to_num(bary, nan=1.0 / 3.0), 0.0, 1.0)
        bary /= bary.sum(axis=1, keepdims=True)
        if self.corner_uv is not None and self.image is not None:
            uv = np.einsum("nk,nkj->nj", bary, self.corner_uv[tri])
            srgb = sample_texture(self.image, uv)
        elif self.corner_colours is not None:
            srgb = np.einsum("nk,nkj->nj", bary, self.corner_colours[tri])
        else:
            srgb = np.broadcast_to(np.asarray(GREY, np.float32), (len(tri), 3))
        return _look(np.asarray(srgb, np.float32), look)


def sample_texture(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples float32[N, 3] in [0, 1] of ``image`` uint8[h, w, 3] at texture coordinates
    uv [N, 2] (OpenGL: u right, v up, texel centres at (i + ½) / size, repeating beyond [0, 1])."""
    h, w = image.shape[:2]
    x = np.asarray(uv[:, 0], np.float64) * w - 0.5
    y = (1.0 - np.asarray(uv[:, 1], np.float64)) * h - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.astype(np.int64) % w, y0.astype(np.int64) % h
    x1, y1 = (x0 + 1) % w, (y0 + 1) % h
    top = image[y0, x0] * (1.0 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1.0 - fx) + image[y1, x1] * fx
    return ((top * (1.0 - fy) + bottom * fy) / 255.0).astype(np.float32)


def _look(srgb: np.ndarray, look: meshes.InstanceLook) -> np.ndarray:
    """sRGB float32[N, 3] after the look's hue / saturation / value change, in linear RGB."""
    if (look.hue_shift, look.saturation, look.value) != (0.0, 1.0, 1.0):
        hsv = cv2.cvtColor(np.clip(srgb, 0.0, 1.0).reshape(-1, 1, 3), cv2.COLOR_RGB2HSV)
        hsv = hsv.reshape(-1, 3)
        hsv[:, 0] = (hsv[:, 0] + 360.0 * look.hue_shift) % 360.0
        hsv[:, 1] = np.minimum(1.0, hsv[:, 1] * look.saturation)
        hsv[:, 2] = np.minimum(1.0, hsv[:, 2] * look.value)
        srgb = cv2.cvtColor(hsv.reshape(-1, 1, 3), cv2.COLOR_HSV2RGB).reshape(-1, 3)
    return np.power(np.clip(srgb, 0.0, 1.0), 2.2).astype(np.float32)


def texture_files(path: pathlib.Path) -> list[str]:
    """The file names in a PLY header's ``comment TextureFile NAME`` lines (relative to it)."""
    names = []
    with open(path, "rb") as f:
        for raw in f:
            try:  # headers are ASCII by the format, UTF-8 where a tool wrote a name in it
                line = raw.decode("utf-8").strip()
            except UnicodeDecodeError:
                line = raw.decode("latin-1").strip()
            if line == "end_header":
                break
            parts = line.split(None, 2)
            if len(parts) == 3 and parts[0] == "comment" and parts[1].lower() == "texturefile":
                names.append(parts[2].strip())
    return names


def _texture(path: pathlib.Path, faces: np.ndarray, triangles: np.ndarray) -> MeshTexture:
    """The colours of the PLY ``path`` whose faces [F, 3] and triangles [F, 3, 3] (m) are given
    (see the module docstring for the order in which a texture and colours are taken)."""
    with open(path, "rb") as f:
        raw = load_ply(f, skip_materials=True)  # the faces of models.load_mesh, in its order
    count = len(np.asarray(raw["vertices"]))
    uv = getattr(raw.get("visual"), "uv", None)
    vertex_colours, face_colours = raw.get("vertex_colors"), raw.get("face_colors")
    names, missing = texture_files(path), None
    for what, values in (("texture coordinates", uv), ("vertex colours", vertex_colours),
                         ("face colours", face_colours)):  # fmt: skip
        if values is not None and not np.isfinite(np.asarray(values, np.float64)).all():
            bad = int((~np.isfinite(np.asarray(values, np.float64))).any(-1).sum())
            raise DatasetError(f"{path}: {bad} of its {what} are NaN or infinite")
    if names and uv is not None and len(uv) == count:
        image_path = path.parent / names[0]
        image = cv2.imread(str(image_path), cv2.IMREAD_COLOR) if image_path.is_file() else None
        if image is not None:
            corner_uv = np.asarray(uv, np.float32)[faces]
            return MeshTexture(triangles, corner_uv=corner_uv, image=image[:, :, ::-1].copy())
        missing = image_path
    if vertex_colours is not None and len(vertex_colours) == count:
        colours = _unit_colours(vertex_colours)[faces]
        texture = MeshTexture(triangles, corner_colours=colours)
        instead = "its vertex colours"
    elif face_colours is not None and len(face_colours) == len(faces):
        colours = _unit_colours(face_colours)
        texture = MeshTexture(triangles, corner_colours=np.repeat(colours[:, None], 3, axis=1))
        instead = "its face colours"
    else:
        texture, instead = MeshTexture(triangles), "uniform grey"
    if missing is not None:
        log.warning(
            "%s: its texture %s is missing or unreadable: the model renders in %s",
            path, missing, instead,
        )  # fmt: skip
    elif texture.corner_colours is None:
        log.warning(
            "%s has no texture, vertex colours or face colours: the model renders in uniform grey "
            "(its rotation then shows in its shape and shading only)",
            path,
        )
    return texture


def _unit_colours(colours: np.ndarray) -> np.ndarray:
    """PLY colours [n, 3 or 4] (uint8, or floats in [0, 1]) as float32 RGB in [0, 1]; float
    colours on the 0–255 scale (some exporters' ``property float red``), read as such."""
    colours = np.asarray(colours)[:, :3]
    if np.issubdtype(colours.dtype, np.integer):
        return colours.astype(np.float32) / 255.0
    colours = colours.astype(np.float32)
    if colours.size and colours.max() > 1.0:  # [0, 1] clipped them all to white
        colours = colours / 255.0
    return np.clip(colours, 0.0, 1.0)


def model_files(models_dir: PathLike) -> list[pathlib.Path]:
    """The files of a models folder the generator reads and copies: models_info.json, an
    optional classes.json, every obj_XXXXXX.ply it lists and the texture files they name that
    exist (relative to the PLY, which may be in a subfolder), in a fixed order."""
    models_dir = pathlib.Path(models_dir)
    info_path, info = bop.read_models_info(models_dir)
    if not info:
        raise DatasetError(f"{info_path}: lists no object")
    files = [info_path]
    if (models_dir / "classes.json").is_file():
        files.append(models_dir / "classes.json")
    for o in sorted(info):
        ply = models_dir / f"obj_{o:06d}.ply"
        if not ply.is_file():
            raise DatasetError(f"{ply}: model file not found (obj_id {o} of {info_path})")
        files.append(ply)
        for name in texture_files(ply):
            texture = models_dir / name
            if not texture.resolve().is_relative_to(models_dir.resolve()):
                raise DatasetError(
                    f"{ply}: its texture {name} lies outside {models_dir}; keep the textures "
                    "in the models folder (the dataset copies that folder)"
                )
            if texture.is_file() and texture not in files:
                files.append(texture)
    return files


def digest(models_dir: PathLike) -> str:
    """sha256 (hex) over the class names (:func:`class_names`) and the paths relative to the
    folder and bytes of :func:`model_files`: a generated dataset records it, so that changed
    models or names are not mistaken for those it was rendered from, while a copy of the folder
    (the dataset's own ``models/`` among them) digests the same."""
    models_dir = pathlib.Path(models_dir)
    h = hashlib.sha256()
    h.update(json.dumps(class_names(models_dir)).encode() + b"\0")
    for path in model_files(models_dir):
        h.update(path.relative_to(models_dir).as_posix().encode() + b"\0")
        h.update(path.read_bytes())
    return h.hexdigest()


def class_names(models_dir: PathLike) -> list[str]:
    """The class names of a models folder, in obj-id order: from its classes.json, else from a
    classes.json beside it (a dataset root's), else obj_XXXXXX."""
    models_dir = pathlib.Path(models_dir)
    _, info = bop.read_models_info(models_dir)
    root = models_dir if (models_dir / "classes.json").is_file() else models_dir.parent
    return bop.resolve_class_names(None, sorted(info), root)


def load_models(models_dir: PathLike) -> tuple[meshes.ObjectModel, ...]:
    """The models of a BOP ``models/`` folder as generator object models, in obj-id order.

    Args:
      models_dir: the folder (see the module docstring).
    Returns:
      tuple of meshes.ObjectModel: obj_id as in models_info.json, name from classes.json (in
      the folder, else beside it; else obj_XXXXXX), mesh in metres in the model's own frame,
      appearance a :class:`MeshTexture`, symmetries (their rotation parts) from models_info.json.
    Raises:
      DatasetError: naming the file: no models_info.json, a listed PLY missing or without
        triangles, a diameter that is missing or ≤ 0, malformed symmetries, a mesh whose size
        disagrees with its diameter (a model in metres, not BOP's millimetres).
    """
    models_dir = pathlib.Path(models_dir)
    if not models_dir.is_dir():
        raise DatasetError(f"{models_dir}: not a folder (a BOP models/ folder is expected)")
    info_path, info = bop.read_models_info(models_dir)
    if not info:
        raise DatasetError(f"{info_path}: lists no object")
    obj_ids = sorted(info)
    unlisted = sorted(
        p.name for p in models_dir.glob("obj_*.ply")
        if p.stem[4:].isdecimal() and int(p.stem[4:]) not in info
    )  # fmt: skip
    if unlisted:
        log.warning("%s: %d model file(s) that %s does not list, left out of the dataset: %s "
                    "(add an entry with its diameter to render them)", models_dir,
                    len(unlisted), info_path.name, ", ".join(unlisted[:10]))  # fmt: skip
    names = class_names(models_dir)
    out = []
    for o, name in zip(obj_ids, names, strict=True):
        entry, where = info[o], f"obj_id {o}"
        diameter_m = bop.model_diameter_mm(info, o, info_path) / 1000.0
        bop.listed_symmetries(entry, file=info_path, where=where)
        path = models_dir / f"obj_{o:06d}.ply"
        vertices, faces = load_mesh(path, scale=1e-3)
        bop.check_units(path, vertices, diameter_m, info_path)
        rendered = trimesh.Trimesh(np.asarray(vertices, np.float64), faces, process=False)
        texture = _texture(path, faces, np.asarray(rendered.triangles, np.float64))
        rendered.merge_vertices()  # closes UV seams; keeps the faces and their order
        rendered.remove_unreferenced_vertices()
        axes = [
            np.asarray(s["axis"], np.float64) / np.linalg.norm(s["axis"])
            for s in entry.get("symmetries_continuous") or ()
        ]
        discrete = [
            np.asarray(T, np.float64).reshape(4, 4)[:3, :3]
            for T in entry.get("symmetries_discrete") or ()
        ]
        out.append(
            meshes.ObjectModel(
                o,
                name,
                str(path),
                rendered,
                texture,
                np.asarray(axes, np.float64).reshape(-1, 3),
                np.asarray(discrete, np.float64).reshape(-1, 3, 3),
            )
        )
    return tuple(out)
