"""Synthetic generator speed: frames/s for 3-object fruit scenes (16k-face YCB scans) on this CPU.

    .venv/bin/python benchmarks/bench_synthetic.py [--quick]

Rows, per image size (160×120 and 640×480):
- ``render``: ray casting only (``render.render_scene``: per-object model-frame BVHs + plane);
- ``scene BVH``: the alternative design, one BVH of the posed meshes built per frame, every pixel
  cast against it (same scenes) — what ``render`` is compared with;
- ``frame``: a whole image — sampling, ray casting, shading, textures, noise, PNG/JSON writing;
- ``generate ×1`` / ``generate ×2``: end-to-end :func:`synthetic.generate` with 1 and 2 worker
  processes, including the per-run setup (meshes, resting poses, models/*.ply, worker start-up).

Then, per fruit mesh, the resting poses (``meshes.stable_poses``, vectorised) against
trimesh.poses.compute_stable_poses, the loop over the hull's faces it replaces (same output).

The in-process rows also report CPU time (``time.process_time``): on a machine shared with other
jobs, wall time overstates the cost and 1 / CPU time is what one idle core would achieve.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import tempfile
import time

import numpy as np
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

from transpose_jax.data import meshes, render, synthetic
from transpose_jax.data import scene as scene_lib

SIZES = ((120, 160), (480, 640))


def _scenes(size: tuple[int, int], count: int):
    models, casters = synthetic._preset_state("fruit")
    K = synthetic.camera_matrix(size)
    rng = np.random.default_rng(0)
    scenes = [
        scene_lib.sample_scene(
            rng,
            models,
            casters,
            K,
            size,
            num_objects=3,
            distance=synthetic.PRESET_DISTANCE["fruit"],
        )
        for _ in range(count)
    ]
    return models, casters, K, scenes


class _Clock:
    """Wall and CPU milliseconds per item of a timed block."""

    def __init__(self, count: int) -> None:
        self.count = count

    def __enter__(self) -> _Clock:
        self.wall, self.cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc) -> None:
        self.wall = (time.perf_counter() - self.wall) / self.count * 1e3
        self.cpu = (time.process_time() - self.cpu) / self.count * 1e3


def _time_render(size, count) -> tuple[_Clock, _Clock]:
    """Per-frame clocks of render_scene and of a per-frame scene BVH, on the same scenes."""
    models, casters, K, scenes = _scenes(size, count)
    posed = [[(casters[o.model], o.R, o.t) for o in s.objects] for s in scenes]
    render.render_scene(K, size, posed[0], scenes[0].plane)
    with _Clock(count) as ours:
        for s, p in zip(scenes, posed, strict=True):
            render.render_scene(K, size, p, s.plane)
    rays = render.pixel_rays(K, np.arange(size[1]), np.arange(size[0]))
    with _Clock(count) as scene_bvh:
        for s in scenes:
            mesh = trimesh.util.concatenate(
                [models[o.model].mesh.copy().apply_transform(_pose(o.R, o.t)) for o in s.objects]
            )
            RayMeshIntersector(mesh).intersects_first(np.zeros_like(rays), rays)
    return ours, scene_bvh


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _time_frames(size, count, root: pathlib.Path) -> _Clock:
    """Per-frame clock of whole frames (sample, render, shade, write) in this process."""
    synthetic._preset_state("fruit")
    scene = root / "train" / "000000"
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (scene / sub).mkdir(parents=True, exist_ok=True)
    jobs = [
        synthetic._Job(
            root=str(root),
            split="train",
            split_index=0,
            index=i,
            images_per_scene=10**6,
            preset="fruit",
            seed=0,
            image_size=size,
            objects_per_image=(3, 3),
            rgb_noise=2.0,
            depth_noise=0.0,
            textures="model",
            poses="resting",
            cues="none",
            distance=synthetic.PRESET_DISTANCE["fruit"],
        )
        for i in range(count + 1)
    ]
    synthetic._make_frame(jobs[0])
    with _Clock(count) as clock:
        for job in jobs[1:]:
            synthetic._make_frame(job)
    return clock


def _time_generate(size, count, workers, root: pathlib.Path) -> float:
    """Images per second of a whole generate() call (setup included)."""
    start = time.perf_counter()
    synthetic.generate(
        root,
        num_images=count,
        seed=0,
        image_size=size,
        objects_per_image=(3, 3),
        workers=workers,
        progress=False,
    )
    return count / (time.perf_counter() - start)


def _time_stable_poses(quick: bool) -> list[tuple[str, int, float, float]]:
    """(mesh, hull faces, ours s, trimesh s) per fruit model (the banana alone when quick)."""
    rows = []
    for model in meshes.load_preset("fruit"):
        if quick and model.name != "banana":
            continue
        start = time.perf_counter()
        meshes.stable_poses(model.mesh)
        ours = time.perf_counter() - start
        start = time.perf_counter()
        trimesh.poses.compute_stable_poses(model.mesh, seed=0)
        theirs = time.perf_counter() - start
        rows.append((model.name, len(model.mesh.convex_hull.faces), ours, theirs))
    return rows


def main(quick: bool = False) -> dict[str, float]:
    """Measure and print the table; returns the figures keyed ``<row>_<W>x<H>``."""
    results: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        for H, W in SIZES:
            small = W <= 160
            n_render = (20 if small else 5) if quick else (100 if small else 20)
            n_gen = (24 if small else 6) if quick else (200 if small else 40)
            key = f"{W}x{H}"
            ours, scene_bvh = _time_render((H, W), n_render)
            results[f"render_ms_{key}"] = ours.wall
            results[f"render_cpu_ms_{key}"] = ours.cpu
            results[f"scene_bvh_ms_{key}"] = scene_bvh.wall
            results[f"scene_bvh_cpu_ms_{key}"] = scene_bvh.cpu
            results[f"scene_bvh_over_render_{key}"] = scene_bvh.cpu / ours.cpu
            frame = _time_frames((H, W), n_gen, tmp / f"frames_{key}")
            results[f"frame_fps_{key}"] = 1e3 / frame.wall
            results[f"frame_cpu_fps_{key}"] = 1e3 / frame.cpu
            for workers in (1, 2):
                fps = _time_generate((H, W), n_gen, workers, tmp / f"gen{workers}_{key}")
                results[f"generate_x{workers}_fps_{key}"] = fps
    load = os.getloadavg()[0]
    print(f"load average {load:.1f} on {os.cpu_count()} CPUs (wall times are shared-machine times)")
    print(f"{'case':38s} {'160x120':>10s} {'640x480':>10s}")
    rows = [
        ("render, wall (ms/frame)", "render_ms"),
        ("render, CPU (ms/frame)", "render_cpu_ms"),
        ("scene BVH per frame, wall (ms/frame)", "scene_bvh_ms"),
        ("scene BVH per frame, CPU (ms/frame)", "scene_bvh_cpu_ms"),
        ("scene BVH / render (CPU)", "scene_bvh_over_render"),
        ("frame, 1 process, wall (frames/s)", "frame_fps"),
        ("frame, 1 process, 1/CPU (frames/s)", "frame_cpu_fps"),
        ("generate x1, with setup (frames/s)", "generate_x1_fps"),
        ("generate x2, with setup (frames/s)", "generate_x2_fps"),
    ]
    for label, name in rows:
        a, b = results[f"{name}_160x120"], results[f"{name}_640x480"]
        print(f"{label:38s} {a:10.2f} {b:10.2f}")
    print(f"\n{'resting poses':14s} {'hull faces':>10s} {'ours (s)':>9s} {'trimesh (s)':>11s} "
          f"{'trimesh / ours':>14s}")  # fmt: skip
    for name, faces, ours, theirs in _time_stable_poses(quick):
        results[f"stable_poses_s_{name}"], results[f"trimesh_stable_poses_s_{name}"] = ours, theirs
        print(f"{name:14s} {faces:10d} {ours:9.2f} {theirs:11.2f} {theirs / ours:14.1f}")
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames (a smoke run)")
    main(parser.parse_args().quick)
