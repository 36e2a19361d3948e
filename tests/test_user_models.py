"""The synthetic generator on a user's own BOP models folder (``models=``, ``--models``).

Hand-made models in tmp_path: a box with per-vertex colours whose origin is 20 cm off its centre
(the frame must be kept, the box placed in view), a can with face colours and a continuous
symmetry, a textured cube; and the real BOP ycbv models of the happypose sample (their textures
are not in the sample).
"""

from __future__ import annotations

import json
import logging
import pathlib
import shutil

import cv2
import numpy as np
import pytest
import trimesh

from transpose_jax.data import bop, meshes, pipeline, synthetic, user_models
from transpose_jax.data.io import DatasetError

SMALL = dict(num_images=5, image_size=(48, 64), objects_per_image=(1, 2), progress=False)
RED, BLUE, GREEN = (255, 0, 0, 255), (0, 0, 255, 255), (0, 200, 0, 255)
OFFSET = 200.0  # mm: the box's centre from its model origin, along x


def _write_models(folder: pathlib.Path, offset: float = OFFSET) -> pathlib.Path:
    """A box (obj 3, ``offset`` mm from its model origin along x) and a can (obj 7) in mm."""
    folder.mkdir(parents=True)
    box = trimesh.creation.box(extents=(60.0, 40.0, 30.0))  # mm
    box.apply_translation((offset, 0.0, 0.0))  # the model origin far off the box
    colours = np.where(box.vertices[:, :1] > offset, [RED], [BLUE]).astype(np.uint8)
    box.visual.vertex_colors = colours
    (folder / "obj_000003.ply").write_bytes(box.export(file_type="ply", encoding="ascii"))
    can = trimesh.creation.cylinder(radius=25.0, height=70.0, sections=32)
    can.visual.face_colors = np.tile(GREEN, (len(can.faces), 1)).astype(np.uint8)
    (folder / "obj_000007.ply").write_bytes(can.export(file_type="ply", encoding="ascii"))
    info = {
        "3": {"diameter": float(np.linalg.norm([60.0, 40.0, 30.0]))},
        "7": {
            "diameter": float(np.hypot(50.0, 70.0)),
            "symmetries_continuous": [{"axis": [0, 0, 2], "offset": [0, 0, 0]}],
        },
    }
    (folder / "models_info.json").write_text(json.dumps(info))
    (folder / "classes.json").write_text(json.dumps({"3": "box", "7": "can"}))
    return folder


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory) -> pathlib.Path:
    return _write_models(tmp_path_factory.mktemp("user") / "models")


@pytest.fixture(scope="module")
def dataset(models_dir, tmp_path_factory) -> pathlib.Path:
    return synthetic.generate(tmp_path_factory.mktemp("ds") / "ds", models=models_dir, **SMALL)


def _textured_ply(
    folder: pathlib.Path, texture: str | None, *, colours: bool = False
) -> pathlib.Path:
    """A 40 mm cube as an ASCII PLY with per-vertex texture_u / texture_v (u = 0.25 where x < 0,
    0.75 where x > 0; v = 0.25 where y < 0, 0.75 where y > 0) naming ``texture``, a 2×2 image of
    four colours (QUADRANTS, by (x > 0, y > 0)); with ``colours`` also red vertex colours."""
    cube = trimesh.creation.box(extents=(40.0, 40.0, 40.0))
    v, f = cube.vertices, cube.faces
    u, w = np.where(v[:, 0] > 0, 0.75, 0.25), np.where(v[:, 1] > 0, 0.75, 0.25)
    header = ["ply", "format ascii 1.0"]
    header += [f"comment TextureFile {texture}"] if texture else []
    header += [f"element vertex {len(v)}"]
    header += [f"property float {p}" for p in ("x", "y", "z", "texture_u", "texture_v")]
    header += [f"property uchar {c}" for c in ("red", "green", "blue")] if colours else []
    header += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    rows = [
        f"{a} {b} {c} {uu} {vv}" + (" 255 0 0" if colours else "")
        for (a, b, c), uu, vv in zip(v, u, w, strict=True)
    ]
    rows += [f"3 {a} {b} {c}" for a, b, c in f]
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "obj_000001.ply"
    path.write_text("\n".join(header + rows) + "\n")
    (folder / "models_info.json").write_text(json.dumps({"1": {"diameter": 40.0 * 3**0.5}}))
    if texture:
        image = np.zeros((2, 2, 3), np.uint8)  # RGB; row 0 is the top (v = 1)
        for (right, up), rgb in QUADRANTS.items():
            image[0 if up else 1, 1 if right else 0] = rgb
        (folder / texture).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(folder / texture), image[:, :, ::-1])
    return path


#: The textured cube's colour by (x > 0, y > 0) of the point.
QUADRANTS = {(False, False): (255, 0, 0), (True, False): (0, 0, 255),
             (False, True): (0, 255, 0), (True, True): (255, 255, 255)}  # fmt: skip


def _albedo(model: meshes.ObjectModel, mask: np.ndarray, look: meshes.InstanceLook) -> np.ndarray:
    """The model's albedo [n, 3] at the centroids of the faces ``mask`` selects."""
    tri = np.flatnonzero(mask)
    return model.albedo(model.mesh.triangles[tri].mean(axis=1), look, tri)


def test_load_models_keeps_frames_names_symmetries_and_colours(models_dir):
    box, can = user_models.load_models(models_dir)
    assert (box.obj_id, box.name, can.obj_id, can.name) == (3, "box", 7, "can")
    # metres, in the model's own frame: the box spans x in [170, 230] mm, not centred on 0
    np.testing.assert_allclose(box.mesh.bounds, [[0.17, -0.02, -0.015], [0.23, 0.02, 0.015]])
    assert not box.symmetric and can.symmetric
    np.testing.assert_allclose(can.continuous_axes, [[0.0, 0.0, 1.0]])
    look = meshes.InstanceLook()
    centres = box.mesh.triangles.mean(axis=1)[:, 0]
    red = _albedo(box, centres > 0.229, look)  # the red end's faces
    blue = _albedo(box, centres < 0.171, look)  # the blue end's
    np.testing.assert_allclose(red, np.tile([1.0, 0.0, 0.0], (len(red), 1)), atol=1e-6)
    np.testing.assert_allclose(blue, np.tile([0.0, 0.0, 1.0], (len(blue), 1)), atol=1e-6)
    green = _albedo(can, np.ones(len(can.mesh.faces), bool), look)
    np.testing.assert_allclose(green, np.tile([0.0, (200 / 255) ** 2.2, 0.0], (len(green), 1)),
                               atol=1e-5)  # fmt: skip
    # an instance look changes the colours (textures="instance"), the default look does not
    brighter = meshes.InstanceLook(value=0.5, hue_shift=1 / 3)
    shifted = _albedo(box, centres > 0.229, brighter)
    np.testing.assert_allclose(shifted[0], [0.0, 0.5**2.2, 0.0], atol=1e-3)
    with pytest.raises(ValueError, match="needs `tri`"):
        box.albedo(box.mesh.vertices, look)


def test_texture_is_sampled_at_the_hit_and_a_missing_one_is_warned_about(tmp_path, caplog):
    """Texels by u right and v up (the image's top row at v = 1), bilinear between texel centres;
    a texture in a subfolder; a missing texture falls back to the vertex colours, then grey."""
    _textured_ply(tmp_path / "tex", "maps/cube.png")
    (cube,) = user_models.load_models(tmp_path / "tex")
    look = meshes.InstanceLook()
    # the +z face's corners are at u, v ∈ {0.25, 0.75}: the texel centres of the 2×2 image
    top = np.flatnonzero(np.isclose(cube.mesh.triangles[:, :, 2], 0.02).all(axis=1))
    for i in top:
        for corner in cube.mesh.triangles[i]:
            point = corner * 0.999 + cube.mesh.triangles[i].mean(axis=0) * 0.001
            want = np.asarray(QUADRANTS[(bool(point[0] > 0), bool(point[1] > 0))]) / 255.0
            got = cube.albedo(point[None], look, np.array([i]))[0]
            np.testing.assert_allclose(got, want**2.2, atol=0.01)
    centre = cube.albedo(np.array([[0.0, 0.0, 0.02]]), look, top[:1])[0]
    mean = np.mean([np.asarray(c) / 255.0 for c in QUADRANTS.values()], axis=0)
    np.testing.assert_allclose(centre, mean**2.2, atol=0.01)  # bilinear: the four texels' mean
    # the sampler has no row limit (cv2.remap's is 32,767)
    many = user_models.sample_texture(np.full((4, 4, 3), 128, np.uint8), np.full((40_000, 2), 0.3))
    np.testing.assert_allclose(many, 128 / 255.0, atol=1e-6)
    assert [p.relative_to(tmp_path / "tex").as_posix() for p in user_models.model_files(
        tmp_path / "tex")] == ["models_info.json", "obj_000001.ply", "maps/cube.png"]  # fmt: skip
    _textured_ply(tmp_path / "lost", "gone.png", colours=True)
    (tmp_path / "lost" / "gone.png").unlink()
    with caplog.at_level(logging.WARNING):
        (red,) = user_models.load_models(tmp_path / "lost")
    assert "gone.png is missing or unreadable: the model renders in its vertex colours" in (
        caplog.text
    )
    np.testing.assert_allclose(_albedo(red, np.ones(12, bool), look), np.tile([1, 0, 0], (12, 1)))
    caplog.clear()
    _textured_ply(tmp_path / "bare", "gone.png")
    (tmp_path / "bare" / "gone.png").unlink()
    with caplog.at_level(logging.WARNING):
        (grey,) = user_models.load_models(tmp_path / "bare")
    assert "gone.png is missing or unreadable: the model renders in uniform grey" in caplog.text
    albedo = _albedo(grey, np.ones(12, bool), look)
    np.testing.assert_allclose(albedo, np.full((12, 3), 0.6**2.2), atol=1e-6)
    caplog.clear()
    _textured_ply(tmp_path / "uv_colours", None, colours=True)
    with caplog.at_level(logging.WARNING):
        (red,) = user_models.load_models(tmp_path / "uv_colours")
    assert not caplog.text  # UVs without a texture: the vertex colours, as they are
    np.testing.assert_allclose(_albedo(red, np.ones(12, bool), look), np.tile([1, 0, 0], (12, 1)))
    _textured_ply(tmp_path / "plain", None)
    with caplog.at_level(logging.WARNING):
        user_models.load_models(tmp_path / "plain")
    assert "has no texture, vertex colours or face colours" in caplog.text
    _textured_ply(tmp_path / "outside", "../elsewhere.png")
    with pytest.raises(DatasetError, match=r"texture \.\./elsewhere\.png lies outside"):
        user_models.model_files(tmp_path / "outside")


def test_uv_seams_are_closed_and_stray_vertices_dropped(tmp_path):
    """A UV-mapped mesh is split along its seams (a vertex per (position, uv)): rendered, it is
    merged by position, so it is closed and rests as the solid would; the faces keep their order
    (the texture is looked up by face); a vertex no face uses is dropped."""
    cube = trimesh.creation.box(extents=(40.0, 40.0, 40.0))
    split = cube.vertices[cube.faces].reshape(-1, 3)  # three vertices of its own per face
    faces = np.arange(len(split)).reshape(-1, 3)
    split = np.concatenate([split, [[0.0, 0.0, -90.0]]])  # a stray vertex 70 mm below
    uv = np.tile([[0.1, 0.1], [0.9, 0.1], [0.5, 0.9]], (len(faces), 1))
    header = ["ply", "format ascii 1.0", f"element vertex {len(split)}"]
    header += [f"property float {p}" for p in ("x", "y", "z", "texture_u", "texture_v")]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    rows = [f"{a} {b} {c} {u} {v}" for (a, b, c), (u, v) in zip(split, [*uv, (0, 0)], strict=True)]
    rows += [f"3 {a} {b} {c}" for a, b, c in faces]
    (tmp_path / "obj_000001.ply").write_text("\n".join(header + rows) + "\n")
    (tmp_path / "models_info.json").write_text(json.dumps({"1": {"diameter": 40.0 * 3**0.5}}))
    (cube_model,) = user_models.load_models(tmp_path)
    mesh = cube_model.mesh
    assert mesh.is_watertight and len(mesh.vertices) == 8
    np.testing.assert_allclose(mesh.triangles, split[faces] / 1000.0, atol=1e-7)
    np.testing.assert_allclose(mesh.bounds, [[-0.02] * 3, [0.02] * 3], atol=1e-7)
    _, probs = meshes.stable_poses(mesh)
    assert len(probs) == 6 and np.allclose(probs, 1 / 6)  # a cube's six faces


def test_a_model_metres_from_its_origin_reads_back(tmp_path):
    """The reader's depth check compared the depth in an object's mask with its origin's depth
    (cam_t_m2c z), which for a model 3 m from its origin lies metres off the object: a correct
    dataset was refused ("depth_scale = 0.1 disagrees with the poses"). It compares with the
    model's centre at its pose now."""
    far = _write_models(tmp_path / "models", offset=3000.0)
    for path in far.glob("obj_000007.*"):  # the box alone: a centred can would pass each image
        path.unlink()
    info = json.loads((far / "models_info.json").read_text())
    (far / "models_info.json").write_text(json.dumps({"3": info["3"]}))
    (far / "classes.json").write_text(json.dumps({"3": "box"}))
    settings = {**SMALL, "num_images": 12, "objects_per_image": (1, 1)}
    root = synthetic.generate(tmp_path / "ds", models=far, **settings)
    for split in ("train", "val", "test"):
        for masks in (False, True):
            ds = bop.BOPDataset(root, split, masks=masks)
            assert sum(len(ds[i]["labels"]) for i in range(len(ds))) > 0 or len(ds) == 0


def test_generated_dataset_reads_back_with_the_users_models(dataset, models_dir):
    manifest = json.loads((dataset / "synthetic.json").read_text())
    assert manifest["params"]["preset"] is None
    assert manifest["params"]["models"] == str(models_dir.absolute())
    assert manifest["params"]["models_digest"] == user_models.digest(models_dir)
    for name in ("models_info.json", "classes.json", "obj_000003.ply", "obj_000007.ply"):
        assert (dataset / "models" / name).read_bytes() == (models_dir / name).read_bytes()
    assert json.loads((dataset / "classes.json").read_text()) == {"3": "box", "7": "can"}
    ds = bop.BOPDataset(dataset, "train")
    assert ds.class_names == ["box", "can"]
    assert ds.models["symmetric"].tolist() == [False, True]
    seen = {0: [], 1: []}
    for i in range(len(ds)):
        record = ds[i]
        for label, mask, R, t in zip(
            record["labels"], record["masks"], record["R"], record["t"], strict=True
        ):
            seen[int(label)].append(record["image"][mask].astype(float).mean(axis=0))
            # the model's frame is kept: the box's centre, 20 cm from its origin, projects into
            # its visible mask's box (a re-centred pose would put it ~20 cm away)
            centre = R @ np.array([OFFSET / 1000.0 if label == 0 else 0.0, 0.0, 0.0]) + t
            u, v = (record["K"] @ centre)[:2] / centre[2]
            ys, xs = np.nonzero(mask)
            assert xs.min() - 2 <= u <= xs.max() + 2 and ys.min() - 2 <= v <= ys.max() + 2
    assert len(seen[0]) + len(seen[1]) == sum(
        len(ds[i]["labels"]) for i in range(len(ds))
    )  # fmt: skip
    info = [json.loads((dataset / s / "000000/scene_gt_info.json").read_text()) for s in
            ("train", "val", "test")]  # fmt: skip
    fractions = [o["visib_fract"] for split in info for im in split.values() for o in im]
    assert min(fractions) > 0.3  # placed by its centre, the box is in view
    assert seen[0] and seen[1]
    can = np.mean(seen[1], axis=0)
    assert can[1] > 2 * max(can[0], can[2])  # the can renders green
    box = np.mean(seen[0], axis=0)
    assert box[0] + box[2] > 3 * box[1]  # the box red and blue


def test_reuse_moved_folder_and_changed_model(dataset, models_dir, tmp_path):
    params = dict(SMALL, models=models_dir)
    assert synthetic.ensure(dataset, **params) == dataset
    moved = tmp_path / "elsewhere"
    shutil.copytree(models_dir, moved)
    assert synthetic.ensure(dataset, **dict(SMALL, models=moved)) == dataset  # same digest
    info = json.loads((moved / "models_info.json").read_text())
    info["7"]["diameter"] += 1.0
    (moved / "models_info.json").write_text(json.dumps(info))
    with pytest.raises(synthetic.DatasetMismatch, match="models_digest"):
        synthetic.ensure(dataset, **dict(SMALL, models=moved))


def test_models_errors_name_the_file_or_parameter(models_dir, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(ValueError, match="preset: 'ycbv' given with models="):
        synthetic.generate(out, preset="ycbv", models=models_dir, **SMALL)
    with pytest.raises(ValueError, match="cues: 'natural' adds the fruit preset's marks"):
        synthetic.generate(out, models=models_dir, cues="natural", **SMALL)
    with pytest.raises(ValueError, match=r"objects_per_image: max 3 > 2 classes of models "):
        synthetic.generate(out, models=models_dir, **{**SMALL, "objects_per_image": (1, 3)})
    with pytest.raises(ValueError, match=r"distance: need 0 < min ≤ max"):
        synthetic.generate(out, models=models_dir, distance=(0.5, 0.2), **SMALL)
    with pytest.raises(ValueError, match=r"models: .*nowhere.*models_info\.json: file not found"):
        synthetic.generate(out, models=tmp_path / "nowhere", **SMALL)
    metres = tmp_path / "metres"
    shutil.copytree(models_dir, metres)
    ply = metres / "obj_000003.ply"
    box = trimesh.load(ply, process=False)
    box.apply_scale(0.001)
    ply.write_bytes(box.export(file_type="ply", encoding="ascii"))
    with pytest.raises(ValueError, match=r"models: .*obj_000003\.ply: the model spans .* mm"):
        synthetic.generate(out, models=metres, **SMALL)
    (metres / "obj_000007.ply").unlink()
    with pytest.raises(ValueError, match=r"obj_000007\.ply: model file not found \(obj_id 7"):
        synthetic.generate(out, models=metres, **SMALL)
    assert not out.exists()


def test_make_dataset_models_flags(models_dir, tmp_path, capsys):
    base = ["--no-progress", "--num-images", "3", "--image-size", "24", "32", "--objects", "1", "2"]
    out = tmp_path / "cli"
    with pytest.raises(SystemExit) as exit_info:
        synthetic.main([*base, "--out", str(out), "--models", str(models_dir), "--preset", "fruit"])
    assert exit_info.value.code == 2
    assert "--preset: 'fruit' given with models=" in capsys.readouterr().err
    args = [*base, "--out", str(out), "--models", str(models_dir), "--distance", "0.4", "0.6"]
    assert synthetic.main(args) == 0
    params = json.loads((out / "synthetic.json").read_text())["params"]
    assert params["distance"] == [0.4, 0.6] and params["models"] == str(models_dir.absolute())
    depth = cv2.imread(str(out / "train/000000/depth/000000.png"), cv2.IMREAD_UNCHANGED)
    centre = depth[10:14, 14:18].astype(float) * synthetic.DEPTH_SCALE / 1000.0
    assert 0.3 < centre.mean() < 0.7  # the table within the distance range (tilted ≤ 40°)


def test_config_data_models(models_dir, tmp_path):
    """data.models renders the folder's objects; objects_per_image defaults to at most its two
    classes; the generator's errors name their config key; a BOP dataset refuses data.models."""
    data = dict(dataset="synthetic", root=str(tmp_path / "cfg"), preset="ycbv",
                models=str(models_dir), num_images=(3, 1, 1), render_size=(24, 32),
                seed=0)  # fmt: skip
    with pytest.raises(pipeline.ConfigError, match=r"data\.models=.* and config\.data\.preset"):
        pipeline.build_dataset(data, "train")
    data["preset"] = "fruit"  # the config default, which data.models replaces
    ds = pipeline.build_dataset(data, "train")
    assert len(ds) == 3 and ds.class_names == ["box", "can"]
    manifest = json.loads((tmp_path / "cfg" / "synthetic.json").read_text())
    assert manifest["params"]["objects_per_image"] == [1, 2]
    other = {**data, "root": str(tmp_path / "other")}
    with pytest.raises(pipeline.ConfigError, match=r"config\.data\.distance: need"):
        pipeline.build_dataset({**other, "distance": (0, 1)}, "val")
    with pytest.raises(pipeline.ConfigError, match=r"config\.data\.cues: 'natural' adds the fruit"):
        pipeline.build_dataset({**other, "cues": "natural"}, "val")
    with pytest.raises(pipeline.ConfigError, match=r"data\.models=.* is read for data\.dataset"):
        pipeline.build_dataset({**data, "dataset": "bop"}, "val")


def test_the_real_bop_ycbv_models_render(shared_data, tmp_path, caplog):
    """The happypose sample's BOP ycbv models (mm, UV-mapped; their texture images are not in
    the sample, so they render grey, warned about) make a dataset that reads back."""
    src = shared_data / "ycbv_bop_models_happypose" / "models"
    folder = tmp_path / "models"
    folder.mkdir()
    for name in ("obj_000001.ply", "obj_000002.ply"):
        shutil.copy(src / name, folder)
    info = json.loads((src / "models_info.json").read_text())
    info["1"] = {"diameter": 172.063}  # BOP ycbv's master chef can (the sample lists obj 2 only)
    (folder / "models_info.json").write_text(json.dumps(info))
    with caplog.at_level(logging.WARNING):
        root = synthetic.generate(tmp_path / "ds", models=folder, **SMALL)
    assert "obj_000001.png is missing or unreadable" in caplog.text
    ds = bop.BOPDataset(root, "train")
    assert ds.class_names == ["obj_000001", "obj_000002"] and len(ds) == 3
    record = ds[0]
    assert len(record["labels"]) >= 1 and record["masks"].any(axis=(1, 2)).all()


def test_models_folder_errors_are_dataset_errors(tmp_path):
    with pytest.raises(DatasetError, match="not a folder"):
        user_models.load_models(tmp_path / "absent")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "models_info.json").write_text("{}")
    with pytest.raises(DatasetError, match="lists no object"):
        user_models.load_models(tmp_path / "empty")
    # through the generator: named, not "--objects: ... got (1, 0)" from the default count
    with pytest.raises(ValueError, match=r"models: .*empty.*models_info\.json: lists no object"):
        synthetic.generate(tmp_path / "out", models=tmp_path / "empty", **SMALL)


def test_broken_user_models_are_named_not_rendered(models_dir, tmp_path):
    """NaN texture coordinates or colours rendered black objects behind a numpy warning; a face
    naming a vertex past the end was a bare IndexError; a flat model crashed in Qhull; a
    distance nearer than a model is wide, a RuntimeError naming no parameter."""
    out = tmp_path / "out"
    broken = tmp_path / "broken"
    shutil.copytree(models_dir, broken)
    ply = broken / "obj_000003.ply"
    box = trimesh.load(ply, process=False)
    header = ["ply", "format ascii 1.0", f"element vertex {len(box.vertices)}", "property float x",
              "property float y", "property float z", "property float red",
              "property float green", "property float blue", f"element face {len(box.faces)}",
              "property list uchar int vertex_indices", "end_header"]  # fmt: skip

    def write(colours, faces):  # an ASCII PLY of the box with float colours in [0, 1], or none
        values = box.vertices if colours is None else np.hstack([box.vertices, colours])
        rows = [" ".join(f"{x:g}" for x in row) for row in values]
        head = [
            h for h in header if colours is not None or not h.endswith(("red", "green", "blue"))
        ]
        ply.write_text("\n".join([*head, *rows, *(f"3 {a} {b} {c}" for a, b, c in faces)]))

    grey = np.full((len(box.vertices), 3), 0.5)
    write(np.where(np.arange(len(grey))[:, None] == 2, np.nan, grey), box.faces)
    with pytest.raises(ValueError, match=r"obj_000003\.ply: 1 of its vertex colours are NaN"):
        synthetic.generate(out, models=broken, **SMALL)
    write(None, np.where(np.arange(len(box.faces))[:, None] == 0, [0, 1, 99], box.faces))
    with pytest.raises(ValueError, match=r"obj_000003\.ply: a face names vertex 99, but the "
                                         r"model has 8 vertices \(0 to 7\)"):  # fmt: skip
        synthetic.generate(out, models=broken, **SMALL)
    plate = trimesh.Trimesh(
        [[0, 0, 0], [60, 0, 0], [60, 40, 0], [0, 40, 0]], [[0, 1, 2], [0, 2, 3]]
    )
    ply.write_bytes(plate.export(file_type="ply", encoding="ascii"))
    with pytest.raises(
        ValueError,
        match=r"poses: .*obj_000003\.ply: its convex hull has no volume \(a flat model\)",
    ):
        synthetic.generate(out, models=broken, **SMALL)
    synthetic.generate(out, models=broken, poses="uniform", **SMALL)  # it renders, unrested
    with pytest.raises(ValueError, match=r"distance: min 0\.05 m is not farther than can is "
                                         r"across \(0\.086 m\)"):  # fmt: skip
        synthetic.generate(tmp_path / "near", models=models_dir, distance=(0.05, 0.06), **SMALL)


def test_the_fruit_presets_own_models_folder_renders_the_preset(tmp_path):
    """The fruit preset's written models/ (vertex colours sampled from its procedural textures,
    classes.json beside it) given back as a models folder renders the preset's scenes: the same
    classes, poses within a few mm (the resting poses of the re-read meshes), images within a
    few 8-bit levels (vertex colours interpolated against the texture at the hit)."""
    params = dict(num_images=4, image_size=(48, 64), progress=False, split_fractions=(1, 0, 0))
    preset = synthetic.generate(tmp_path / "preset", **params)
    again = synthetic.generate(tmp_path / "again", models=preset / "models", **params)
    assert (again / "classes.json").read_text() == (preset / "classes.json").read_text()
    scene = "train/000000"
    gt_a = json.loads((preset / scene / "scene_gt.json").read_text())
    gt_b = json.loads((again / scene / "scene_gt.json").read_text())
    for im in gt_a:
        assert [o["obj_id"] for o in gt_a[im]] == [o["obj_id"] for o in gt_b[im]]
        for a, b in zip(gt_a[im], gt_b[im], strict=True):
            assert np.abs(np.subtract(a["cam_t_m2c"], b["cam_t_m2c"])).max() < 10.0  # mm
    for path in sorted((preset / scene / "rgb").glob("*.png")):
        a = cv2.imread(str(path)).astype(float)
        b = cv2.imread(str(again / scene / "rgb" / path.name)).astype(float)
        assert np.abs(a - b).mean() < 4.0, path.name
        assert (np.abs(a - b).max(axis=2) > 20).mean() < 0.05, path.name


def test_edited_models_are_rendered_anew_in_one_process(models_dir, tmp_path):
    """The models are cached per process by their digest: a box moved 30 cm in its folder
    renders moved (the BOP reader checks every box against the model's image at its pose)."""
    folder = tmp_path / "models"
    shutil.copytree(models_dir, folder)
    params = dict(SMALL, models=folder)
    root = synthetic.ensure(tmp_path / "ds", **params)
    ply = folder / "obj_000003.ply"
    box = trimesh.load(ply, process=False)
    box.apply_translation((300.0, 0.0, 0.0))
    ply.write_bytes(box.export(file_type="ply", encoding="ascii"))
    root = synthetic.ensure(root, replace=True, **params)
    ds = bop.BOPDataset(root, "train")
    assert ds.models["meshes"][0][0][:, 0].min() > 0.46  # the copied model, moved
    boxes = sum(int((ds[i]["labels"] == 0).sum()) for i in range(len(ds)))  # checked on read
    assert boxes > 0


def test_names_beside_the_folder_count_and_the_datasets_copy_stands_in(models_dir, tmp_path):
    """A classes.json beside the models folder names the classes and enters the digest; with
    data.models gone (evaluation elsewhere), the copy in data.root/models is read instead."""
    folder = tmp_path / "user" / "models"
    shutil.copytree(models_dir, folder)
    (folder / "classes.json").unlink()
    unnamed = user_models.digest(folder)
    (folder.parent / "classes.json").write_text(json.dumps({"3": "widget", "7": "tin"}))
    assert user_models.class_names(folder) == ["widget", "tin"]
    assert user_models.digest(folder) != unnamed
    data = dict(dataset="synthetic", root=str(tmp_path / "ds"), preset="fruit",
                models=str(folder), num_images=(3, 1, 1), render_size=(24, 32), seed=0)  # fmt: skip
    pipeline.build_dataset(data, "train")
    root = tmp_path / "ds"
    assert user_models.digest(root / "models") == user_models.digest(folder)
    stamp = (root / "synthetic.json").stat().st_mtime_ns
    shutil.rmtree(tmp_path / "user")
    ds = pipeline.build_dataset(data, "test")
    assert ds.class_names == ["widget", "tin"]
    assert (root / "synthetic.json").stat().st_mtime_ns == stamp  # reused, not rendered again


def test_float_colours_on_the_0_255_scale_and_utf8_texture_names(tmp_path):
    """``property float red`` = 200 rendered white (clipped to [0, 1]); a texture named in UTF-8
    in the PLY header was read as Latin-1 and not found."""
    scaled = user_models._unit_colours(np.array([[200.0, 30.0, 30.0], [0.0, 255.0, 0.0]]))
    np.testing.assert_allclose(scaled, [[200 / 255, 30 / 255, 30 / 255], [0.0, 1.0, 0.0]])
    unit = user_models._unit_colours(np.array([[0.8, 0.1, 0.1]]))
    np.testing.assert_allclose(unit, [[0.8, 0.1, 0.1]], rtol=1e-6)
    ply = tmp_path / "obj_000001.ply"
    header = "ply\nformat ascii 1.0\ncomment TextureFile my tex é.png\nend_header\n"
    ply.write_bytes(header.encode("utf-8"))
    assert user_models.texture_files(ply) == ["my tex é.png"]
    ply.write_bytes(header.encode("latin-1"))  # an older tool's Latin-1 header still reads
    assert user_models.texture_files(ply) == ["my tex é.png"]


def test_a_model_file_models_info_does_not_list_is_named(tmp_path, caplog):
    """obj_000009.ply beside the listed models was left out of the dataset without a word."""
    folder = _write_models(tmp_path / "models")
    shutil.copy(folder / "obj_000003.ply", folder / "obj_000009.ply")
    with caplog.at_level(logging.WARNING, logger="transpose_jax.data.user_models"):
        models = user_models.load_models(folder)
    assert [m.obj_id for m in models] == [3, 7]
    assert (
        "1 model file(s) that models_info.json does not list, left out of the dataset: "
        "obj_000009.ply"
    ) in caplog.text


def test_objects_rendered_too_small_to_see_are_warned_about(models_dir, tmp_path, caplog):
    """--distance 200 300 (metres) wrote a dataset of objects a pixel across, without a word."""
    with caplog.at_level(logging.WARNING, logger="transpose_jax.data.synthetic"):
        synthetic.generate(tmp_path / "far", models=models_dir, distance=(200.0, 300.0), **SMALL)
    assert "rendered objects show fewer than 16 visible pixels" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="transpose_jax.data.synthetic"):
        synthetic.generate(tmp_path / "near", models=models_dir, **SMALL)
    assert "visible pixels" not in caplog.text


def test_a_model_in_georeferenced_coordinates_is_refused(tmp_path):
    """A 72 mm box at (4.5e8, 5.2e9, 1e5) mm became flat in float32 (512 mm steps) and was
    refused as "a flat model"; the advice it gave rendered empty images."""
    from transpose_jax.data.models import load_mesh

    box = trimesh.creation.box(extents=(60.0, 40.0, 20.0))
    far = np.array([4.5e8, 5.2e9, 1e5])  # mm
    box.vertices = np.asarray(box.vertices, np.float64) + far
    path = tmp_path / "obj_000001.ply"
    path.write_bytes(box.export(file_type="ply", encoding="ascii"))
    with pytest.raises(DatasetError, match=r"obj_000001\.ply: the model lies up to 5\.2e\+09 "
                       r"\(its units\) from its origin but spans \d+: in float32.* move the "
                       r"model's origin near it"):  # fmt: skip
        load_mesh(path, scale=1e-3)
    box.vertices = np.asarray(box.vertices) - far + np.array([1e5, 2e5, 0.0])  # 200 m: kept
    path.write_bytes(box.export(file_type="ply", encoding="ascii"))
    vertices, _ = load_mesh(path, scale=1e-3)
    np.testing.assert_allclose(np.ptp(vertices, axis=0), [0.06, 0.04, 0.02], atol=1e-4)
