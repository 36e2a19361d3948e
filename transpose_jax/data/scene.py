"""Random table-top scenes of posed objects and their shading, for the synthetic generator.

:func:`sample_scene` draws one scene: a tilted, textured ground plane facing the camera, objects of
distinct classes resting on it (stable poses, or uniformly random orientations), spread so that
they partly occlude each other, and a point light. :func:`shade` turns its ray-cast render
(:mod:`transpose_jax.data.render`: depth, masks, model-frame hit points) into a linear-RGB image
with Lambertian shading plus ambient light. :mod:`transpose_jax.data.synthetic` writes the frames
as a BOP dataset.
"""

from __future__ import annotations

import colorsys
import dataclasses
import functools
from collections.abc import Sequence

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from transpose_jax.data import meshes, render
from transpose_jax.data.user_models import sample_texture

BACKGROUNDS = ("planks", "tiles", "checker", "mottled")
# "model": every instance of a class wears its model's texture (the PLY's vertex colours), as in
# BOP datasets, where each object is one textured model; "instance": every object instance its
# own look (pattern placement, hue, brightness, strength), a harder, domain-randomised variant.
TEXTURES = ("model", "instance")


# ----------------------------------------------------------------------------- sampling
@dataclasses.dataclass(frozen=True)
class Light:
    """A point light: irradiance = colour · cos θ · (|position − reference|² / |position − x|²)
    + ambient (linear RGB)."""

    position: np.ndarray
    reference: np.ndarray
    colour: np.ndarray
    ambient: np.ndarray


@dataclasses.dataclass(frozen=True)
class Background:
    """Texture of the ground plane: kind in BACKGROUNDS, two linear-RGB colours, the pattern
    period (m), its in-plane rotation (rad) and a noise seed — or, with ``photo`` (uint8 sRGB
    [h, w, 3], one of the user's ``backgrounds``), that photo tiled with its width spanning
    ``photo_width`` m, turned by the same angle."""

    kind: str
    colours: np.ndarray
    period: float
    angle: float
    seed: int
    photo: np.ndarray | None = None
    photo_width: float = 1.0


@dataclasses.dataclass(frozen=True)
class Placed:
    """One object instance: index into the preset's models, pose x_cam = R x_model + t (m), look."""

    model: int
    R: np.ndarray
    t: np.ndarray
    look: meshes.InstanceLook


@dataclasses.dataclass(frozen=True)
class Scene:
    """One random scene: the ground plane, the placed objects, the light and the plane's texture."""

    plane: render.Plane
    objects: list[Placed]
    light: Light
    background: Background


def _random_colour(rng: np.random.Generator) -> np.ndarray:
    h, s, v = rng.uniform(0, 1), rng.uniform(0.05, 0.6), rng.uniform(0.25, 0.9)
    return np.power(np.asarray(colorsys.hsv_to_rgb(h, s, v), np.float32), 2.2)


def sample_scene(
    rng: np.random.Generator,
    models: Sequence[meshes.ObjectModel],
    casters: Sequence[render.RayCaster],
    K: np.ndarray,
    image_size: tuple[int, int],
    *,
    num_objects: int,
    distance: tuple[float, float],
    textures: str = "model",
    resting: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
    photos: Sequence[np.ndarray] = (),
) -> Scene:
    """Draw a random scene.

    The table plane faces the camera at a tilt of 0–40° (0 = top-down) and a roll of ±20°, through
    the point (0, 0, D), D ~ U(distance) metres (``K [3, 3]`` of the ``image_size`` (H, W)
    image). Objects of `num_objects` distinct classes rest on the plane at their lowest vertex,
    their bounding-box centres above the plane points seen by pixels drawn from the central 70 %
    of the image, at least ~0.9·(r_i + r_j) apart (relaxed when crowded). Their rotations: with
    `resting` (per model, the (rotations [n, 3, 3] into a +z-up table frame, probabilities [n]) of
    meshes.stable_poses) one resting pose drawn with its probability and turned about the table
    normal by a uniform angle, R = [e1 e2 n] · Rz(φ) · R_pose; without, uniformly random.
    `textures` (one of TEXTURES) picks a random look per instance or the model's own; both draw the
    same random numbers, so the two differ in the textures only. With ``photos`` (uint8 sRGB
    images) the table wears one of them instead of a procedural pattern, its width 0.3–1.2 m
    times D / 0.55 m (as many pixels whatever the framing), chosen by the pattern's draws (the
    same random numbers: the scenes differ in the table only).
    """
    H, W = image_size
    if textures not in TEXTURES:
        raise ValueError(f"textures: {textures!r} is not one of {TEXTURES}")
    if not 0 <= num_objects <= len(models):
        raise ValueError(f"num_objects: {num_objects} not in [0, {len(models)}] (distinct classes)")
    if resting is not None and len(resting) != len(models):
        raise ValueError(f"resting: {len(resting)} pose sets for {len(models)} models")
    tilt, roll = np.radians(rng.uniform(0.0, 40.0)), np.radians(rng.uniform(-20.0, 20.0))
    c, s = np.cos(roll), np.sin(roll)
    normal = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.array(
        [0, -np.sin(tilt), -np.cos(tilt)]
    )
    point = np.array([0.0, 0.0, rng.uniform(*distance)])
    e1 = np.array([1.0, 0.0, 0.0]) - normal[0] * normal
    e1 /= np.linalg.norm(e1)
    plane = render.Plane(normal, point, np.stack([e1, np.cross(normal, e1)]))
    table = np.stack([e1, np.cross(normal, e1), normal], axis=1)  # table frame (z = n) → camera
    Kinv = np.linalg.inv(K)

    classes = rng.choice(len(models), size=num_objects, replace=False)
    placed: list[Placed] = []
    spots: list[tuple[np.ndarray, float]] = []
    for k in classes:
        radius = 0.5 * float(np.ptp(models[k].mesh.bounds, axis=0).max())
        if resting is None:
            R = Rotation.random(random_state=rng).as_matrix()
        else:
            rotations, probs = resting[k]
            pose = rotations[rng.choice(len(probs), p=probs)]
            R = table @ Rotation.from_rotvec([0.0, 0.0, rng.uniform(0, 2 * np.pi)]).as_matrix()
            R = R @ pose
        hull = np.einsum("nk,jk->nj", casters[k].hull_vertices, R)
        lowest = float(np.einsum("nk,k->n", hull, normal).min())
        # The bounding-box centre, not the model origin, goes above the drawn point: a user's
        # model may have its origin far from its geometry (a preset's are centred: no change).
        centre = R @ models[k].mesh.bounds.mean(axis=0)
        along = centre - float(centre @ normal) * normal
        for attempt in range(200):
            uv = rng.uniform([0.15 * W, 0.15 * H], [0.85 * W, 0.85 * H])
            ray = Kinv @ np.array([uv[0], uv[1], 1.0])
            q = float(normal @ point) / float(normal @ ray) * ray
            spacing = 0.9 * (1.0 - attempt / 200.0)
            if all(np.linalg.norm(q - p) >= spacing * (radius + r) for p, r in spots):
                t = q - lowest * normal - along
                if (hull[:, 2] + t[2]).min() > 0.05:
                    break
        else:
            raise ValueError(
                f"distance: could not place {models[k].name} ({2 * radius:.3g} m across) on a "
                f"table {point[2]:.3g} m from the camera with all of it in front of the camera; "
                "give a larger distance"
            )
        spots.append((q, radius))
        look = meshes.InstanceLook.sample(rng)
        placed.append(
            Placed(int(k), R, t, look if textures == "instance" else meshes.InstanceLook())
        )

    D = point[2]
    lateral = rng.normal(size=2) * 0.5 * D
    position = point + rng.uniform(0.6, 1.5) * D * normal + lateral @ plane.axes
    tint = np.array([1.0 + rng.uniform(-0.1, 0.1), 1.0, 1.0 + rng.uniform(-0.1, 0.1)])
    light = Light(
        position=position,
        reference=point,
        colour=rng.uniform(0.75, 1.25) * tint,
        ambient=rng.uniform(0.1, 0.3) * tint,
    )
    background = Background(
        kind=str(rng.choice(BACKGROUNDS)),
        colours=np.stack([_random_colour(rng), _random_colour(rng)]),
        period=float(rng.uniform(0.04, 0.2)),
        angle=float(rng.uniform(0.0, np.pi)),
        seed=int(rng.integers(0, 2**31 - 1)),
    )
    if len(photos):
        background = dataclasses.replace(
            background,
            photo=photos[background.seed % len(photos)],
            # 0.3-1.2 m at the fruit preset's mean distance, scaled with the scene's
            photo_width=(0.3 + 0.9 * (background.period - 0.04) / 0.16) * float(point[2]) / 0.55,
        )
    return Scene(plane, placed, light, background)


# ----------------------------------------------------------------------------- shading
def background_albedo(bg: Background, coords: np.ndarray) -> np.ndarray:
    """Linear-RGB albedo [N, 3] of the plane at in-plane coordinates [N, 2] (m)."""
    c, s = np.cos(bg.angle), np.sin(bg.angle)
    if bg.photo is not None:  # tiled: u across the photo's width, v up its height
        turned = np.einsum("nk,kj->nj", coords, np.array([[c, -s], [s, c]]))
        h, w = bg.photo.shape[:2]
        # the plane's second axis points up the image (its normal faces the camera): v along it
        # keeps the photo unmirrored, its top row up where the plane is seen straight on
        uv = np.stack([turned[:, 0] / bg.photo_width,
                       turned[:, 1] / (bg.photo_width * h / w)], axis=1)  # fmt: skip
        return np.power(sample_texture(bg.photo, uv), 2.2).astype(np.float32)
    a = np.einsum("nk,kj->nj", coords, np.array([[c, -s], [s, c]]) / bg.period)
    c0, c1 = bg.colours[0], bg.colours[1]
    if bg.kind == "planks":
        plank = np.floor(a[:, 1])
        tone = meshes.value_noise(np.stack([plank * 7.3, plank * 1.9], 1), bg.seed)
        grain = meshes.fbm(np.stack([a[:, 0] * 1.5, a[:, 1] * 30.0], 1), bg.seed + 1, octaves=2)
        m = np.clip(0.6 * tone + 0.6 * grain - 0.2, 0.0, 1.0)
        seam = (a[:, 1] - plank) < 0.03
        out = c0 * (1.0 - m[:, None]) + c1 * m[:, None]
        return np.where(seam[:, None], out * 0.4, out)
    if bg.kind == "tiles":
        cell = np.floor(a)
        tone = meshes.value_noise(cell * 3.1 + 0.5, bg.seed)
        grout = ((a - cell) < 0.05).any(axis=1)
        out = c0 * (1.0 - 0.35 * tone[:, None])
        return np.where(grout[:, None], c1 * 0.6, out)
    if bg.kind == "checker":
        odd = (np.floor(a).sum(axis=1) % 2).astype(bool)
        shade = 0.9 + 0.1 * meshes.value_noise(a * 4.0, bg.seed)
        return np.where(odd[:, None], c1, c0) * shade[:, None]
    m = meshes.fbm(a * 2.0, bg.seed, octaves=3)  # "mottled"
    m = np.clip(2.0 * m - 0.5, 0.0, 1.0)
    return c0 * (1.0 - m[:, None]) + c1 * m[:, None]


def _lambert(albedo, points, normals, light: Light) -> np.ndarray:
    """albedo · (colour · max(0, n·l) · falloff + ambient), normals turned toward the camera."""
    dot = functools.partial(np.einsum, "nk,nk->n")
    to_light = light.position - points
    dist2 = dot(to_light, to_light)
    cos = dot(normals, to_light) / np.sqrt(dist2)
    cos = np.maximum(np.where(dot(normals, points) > 0.0, -cos, cos), 0.0)  # normal faces camera
    ref2 = float(((light.position - light.reference) ** 2).sum())
    irradiance = light.colour[None] * (cos * ref2 / dist2)[:, None] + light.ambient[None]
    return albedo * irradiance.astype(np.float32)


@functools.lru_cache(maxsize=8)
def _half_rays(K: tuple[float, ...], H: int, W: int) -> np.ndarray:
    """Rays through the centres of 2×2 pixel blocks, (2j + ½, 2i + ½), [⌈H/2⌉·⌈W/2⌉, 3]."""
    K = np.asarray(K).reshape(3, 3)
    rays = render.pixel_rays(
        K, np.arange((W + 1) // 2) * 2 + 0.5, np.arange((H + 1) // 2) * 2 + 0.5
    )
    rays.flags.writeable = False
    return rays


def _shade_plane(scene: Scene, K: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    """The lit plane texture float32[H, W, 3], shaded at half resolution (one sample per 2×2
    block) and bilinearly upsampled: it is smooth but for seams and grout, and costs a quarter."""
    H, W = image_hw
    rays = _half_rays(tuple(np.asarray(K, np.float64).ravel()), H, W)
    s = render.plane_depth(scene.plane, rays)
    ok = np.isfinite(s)
    points = s[ok, None] * rays[ok]
    albedo = background_albedo(scene.background, render.plane_coords(scene.plane, points))
    normals = np.broadcast_to(scene.plane.normal, points.shape)
    half = np.zeros((len(rays), 3), np.float32)
    half[ok] = _lambert(albedo, points, normals, scene.light)
    half = half.reshape((H + 1) // 2, (W + 1) // 2, 3)
    return cv2.resize(half, (W, H), interpolation=cv2.INTER_LINEAR)


def shade(
    scene: Scene,
    frame: render.SceneRender,
    models: Sequence[meshes.ObjectModel],
    casters: Sequence[render.RayCaster],
    K: np.ndarray,
) -> np.ndarray:
    """Linear-RGB image float32[H, W, 3] of a rendered scene (Lambertian, one point light)."""
    H, W = frame.depth.shape
    rays = frame.rays
    owner = frame.owner.ravel()
    depth = frame.depth.ravel()
    out = np.zeros((H * W, 3), np.float32)
    bg = np.flatnonzero(owner == -1)
    if len(bg):
        out[bg] = _shade_plane(scene, K, (H, W)).reshape(-1, 3)[bg]
    for k, (obj, hits) in enumerate(zip(scene.objects, frame.objects, strict=True)):
        visible = owner[hits.pixels] == k
        pix = hits.pixels[visible]
        if not len(pix):
            continue
        points = hits.points[visible]
        albedo = models[obj.model].albedo(points, obj.look, hits.tri[visible])
        normals = np.einsum(
            "nk,jk->nj", casters[obj.model].normals(hits.tri[visible], points), obj.R
        )
        out[pix] = _lambert(albedo, depth[pix, None] * rays[pix], normals, scene.light)
    return out.reshape(H, W, 3)
