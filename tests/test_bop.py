"""BOP reader: the real BOP ycbv models (happypose sample) in small hand-made scenes in tmp_path.

The scenes are ray-cast from the real meshes (trimesh), written exactly as the BOP toolkit lays
them out (mm, depth_scale, row-major cam_K / cam_R_m2c, bbox x, y, w, h, mask_visib), so the
tests check the reader's conventions and unit conversions against an independent renderer.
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
from scipy.spatial.transform import Rotation

from transpose_jax.data import consistency, synthetic
from transpose_jax.data.bop import BOPDataset, _check_amodal_box, read_frame_list, read_targets
from transpose_jax.data.consistency import projected_extent
from transpose_jax.data.io import DatasetError
from transpose_jax.data.models import diameter, load_mesh, sample_surface

H, W = 120, 160

K = np.array([[266.7, 0.0, 78.2], [0.0, 266.9, 60.3], [0.0, 0.0, 1.0]])  # YCB-V camera / 4
DEPTH_SCALE = 0.1  # depth PNG x 0.1 = mm
# (scene, image) -> [(obj_id, rotvec, t mm)]; image (1, 0) has obj 2 in front of obj 1.
SCENES = {
    (1, 0): [
        (1, [0.3, -0.2, 0.1], [-40.0, 10.0, 900.0]),
        (2, [1.4, 0.3, -0.2], [30.0, 0.0, 750.0]),
    ],
    (1, 1): [],
    (1, 2): [(2, [0.0, 0.5, 2.9], [0.0, -10.0, 1000.0])],
    (2, 0): [(1, [-1.2, 0.1, 0.4], [10.0, 5.0, 800.0])],
}


def _bbox(mask: np.ndarray) -> list[int]:
    """bop_toolkit misc.calc_2d_bbox of a mask: [x_min, y_min, x_max - x_min, y_max - y_min]."""
    if not mask.any():
        return [-1, -1, -1, -1]
    ys, xs = np.nonzero(mask)
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def _render(meshes: dict, objects: list, K=K, hw=(H, W)) -> tuple[np.ndarray, list[np.ndarray]]:
    """Per-object depth (m, inf = miss) of each posed mesh, one ray per pixel centre."""
    h, w = hw
    us, vs = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.stack([us.ravel(), vs.ravel(), np.ones(h * w)], -1) @ np.linalg.inv(K).T
    depths = []
    for obj_id, rotvec, t in objects:
        vertices, faces = meshes[obj_id]
        R = Rotation.from_rotvec(rotvec).as_matrix()
        posed = trimesh.Trimesh(vertices @ R.T + np.asarray(t) / 1000, faces, process=False)
        loc, idx, _ = posed.ray.intersects_location(np.zeros_like(rays), rays, multiple_hits=False)
        z = np.full(h * w, np.inf)
        z[idx] = loc[:, 2]
        depths.append(z.reshape(h, w))
    return rays, depths


def write_bop(root: pathlib.Path, models_src: pathlib.Path) -> None:
    """Write the SCENES as a BOP ``test`` split with the real models (linked, not copied)."""
    (root / "models").mkdir(parents=True)
    meshes = {}
    for o in (1, 2):
        (root / "models" / f"obj_{o:06d}.ply").symlink_to(models_src / f"obj_{o:06d}.ply")
        meshes[o] = load_mesh(models_src / f"obj_{o:06d}.ply", scale=1e-3)
    info = json.loads((models_src / "models_info.json").read_text())
    info["1"] = {  # the master chef can: rotationally symmetric about its axis (as BOP ycbv)
        "diameter": 1000 * diameter(meshes[1][0]),
        "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
    }
    (root / "models" / "models_info.json").write_text(json.dumps(info))
    rng = np.random.default_rng(0)
    for scene in sorted({s for s, _ in SCENES}):
        sdir = root / "test" / f"{scene:06d}"
        for sub in ("rgb", "depth", "mask_visib"):
            (sdir / sub).mkdir(parents=True)
        cams, gts, infos = {}, {}, {}
        for (s, im), objects in SCENES.items():
            if s != scene:
                continue
            _, depths = _render(meshes, objects)
            nearest = np.min(depths, axis=0) if depths else np.full((H, W), np.inf)
            image = rng.integers(0, 40, (H, W, 3), dtype=np.uint8)
            gts[str(im)], infos[str(im)] = [], []
            for k, ((obj_id, rotvec, t), z) in enumerate(zip(objects, depths, strict=True)):
                full = np.isfinite(z)
                visible = full & (z <= nearest)
                image[visible] = [60 + 90 * obj_id, 200 - 60 * obj_id, 120]
                cv2.imwrite(
                    str(sdir / "mask_visib" / f"{im:06d}_{k:06d}.png"),
                    255 * visible.astype(np.uint8),
                )
                R = Rotation.from_rotvec(rotvec).as_matrix()
                gts[str(im)].append(
                    dict(obj_id=obj_id, cam_R_m2c=R.ravel().tolist(), cam_t_m2c=list(t))
                )
                n_full, n_vis = int(full.sum()), int(visible.sum())
                infos[str(im)].append(dict(
                    bbox_obj=_bbox(full), bbox_visib=_bbox(visible), px_count_all=n_full,
                    px_count_visib=n_vis, visib_fract=n_vis / n_full,
                ))  # fmt: skip
            depth_png = np.where(np.isfinite(nearest), nearest * 1000 / DEPTH_SCALE, 0)
            cv2.imwrite(
                str(sdir / "depth" / f"{im:06d}.png"), np.round(depth_png).astype(np.uint16)
            )
            ext = ".png" if scene == 1 else ".jpg"
            cv2.imwrite(str(sdir / "rgb" / f"{im:06d}{ext}"), image[..., ::-1])
            cams[str(im)] = dict(cam_K=K.ravel().tolist(), depth_scale=DEPTH_SCALE)
        for name, data in (("camera", cams), ("gt", gts), ("gt_info", infos)):
            (sdir / f"scene_{name}.json").write_text(json.dumps(data))


@pytest.fixture(scope="module")
def models_src(shared_data) -> pathlib.Path:
    return shared_data / "ycbv_bop_models_happypose" / "models"


@pytest.fixture(scope="module")
def bop_root(tmp_path_factory, models_src) -> pathlib.Path:
    root = tmp_path_factory.mktemp("bop") / "ycbv_mini"
    write_bop(root, models_src)
    return root


@pytest.fixture(scope="module")
def ds(bop_root) -> BOPDataset:
    return BOPDataset(bop_root, "test", class_names=["002_master_chef_can", "003_cracker_box"])


def test_records_in_metres(ds, bop_root):
    assert len(ds) == 4 and ds.image_ids == [(1, 0), (1, 1), (1, 2), (2, 0)]
    assert ds.class_names == ["002_master_chef_can", "003_cracker_box"]
    r = ds[0]
    assert r["id"] == "test/000001/000000"
    assert r["image"].shape == (H, W, 3) and r["image"].dtype == np.uint8
    np.testing.assert_allclose(r["K"], K)
    np.testing.assert_array_equal(r["labels"], [0, 1])  # obj 1 -> class 0, obj 2 -> class 1
    np.testing.assert_allclose(r["t"], [[-0.04, 0.01, 0.9], [0.03, 0.0, 0.75]])
    np.testing.assert_allclose(r["R"][1], Rotation.from_rotvec([1.4, 0.3, -0.2]).as_matrix())
    raw = cv2.imread(
        str(bop_root / "test" / "000001" / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED
    )
    np.testing.assert_allclose(r["depth"], raw * DEPTH_SCALE / 1000, rtol=1e-6)
    assert r["depth"].dtype == np.float32 and 0.6 < r["depth"][r["depth"] > 0].min() < 1.0
    info = json.loads((bop_root / "test" / "000001" / "scene_gt_info.json").read_text())["0"]
    x, y, w, h = info[0]["bbox_visib"]
    np.testing.assert_allclose(r["boxes"][0], [x, y, x + w, y + h])
    assert r["masks"].shape == (2, H, W) and r["masks"].dtype == bool
    assert 0.2 < r["visib_fract"][0] < 0.95 and r["visib_fract"][1] == 1.0  # can behind the box
    assert ds[3]["image"].shape == (H, W, 3)  # the .jpg scene


def test_empty_image_is_a_valid_record(ds):
    r = ds[1]
    assert r["labels"].shape == (0,) and r["R"].shape == (0, 3, 3) and r["t"].shape == (0, 3)
    assert r["boxes"].shape == (0, 4) and r["masks"].shape == (0, H, W)
    assert r["visib_fract"].shape == (0,) and r["depth"].max() == 0


def test_models(ds, models_src):
    m = ds.models
    assert m["names"] == ds.class_names
    assert m["points"].shape == (2, 2048, 3) and m["points"].dtype == np.float32
    np.testing.assert_array_equal(m["symmetric"], [True, False])  # continuous symmetry; none
    assert m["diameter"][1] == pytest.approx(0.269573)  # models_info.json mm -> m
    vertices, _ = load_mesh(models_src / "obj_000002.ply", scale=1e-3)
    assert diameter(vertices) == pytest.approx(0.269573, abs=2e-4)  # the real entry fits the mesh
    # Surface samples lie on the mesh, in metres: the cracker box is 71.7 x 164.0 x 213.5 mm.
    extent = m["points"][1].max(0) - m["points"][1].min(0)
    np.testing.assert_allclose(np.sort(extent), [0.0717, 0.1640, 0.2135], atol=0.004)
    # Every sample lies in the plane of a triangle near it (the box is made of flat faces).
    vertices, faces = m["meshes"][1]
    tri = vertices[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    centre = tri.mean(1)
    pts = m["points"][1][:300]
    near = np.argsort(np.linalg.norm(pts[:, None] - centre[None], axis=-1), axis=1)[:, :8]
    plane = np.abs(np.einsum("pkc,pkc->pk", pts[:, None] - tri[near, 0], normal[near]))
    assert plane.min(1).max() < 1e-5
    again = BOPDataset(ds.root, "test", scenes=[2]).models["points"]
    np.testing.assert_array_equal(again, m["points"])  # deterministic sampling


def test_pose_projects_into_mask_and_depth_matches(ds):
    """Per object: fraction of projected model points inside its visible mask; depth vs surface."""
    for i in range(len(ds)):
        r = ds[i]
        for k, c in enumerate(r["labels"]):
            cam = ds.models["points"][c] @ r["R"][k].T + r["t"][k]
            uvw = cam @ r["K"].T
            u, v = np.round(uvw[:, :2] / uvw[:, 2:]).astype(int).T
            inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
            hit = np.zeros(len(u), bool)
            hit[inside] = r["masks"][k][v[inside], u[inside]]
            frac, visib = hit.mean(), r["visib_fract"][k]
            print(f"{r['id']} class {c}: in-mask {frac:.3f}, visib_fract {visib:.3f}")
            assert frac > (0.85 if visib == 1 else 0.5 * visib)
            # Depth at the visible pixels equals the posed mesh ray-cast to 0.1 mm (PNG units).
            _, (z,) = _render({c + 1: ds.models["meshes"][c]}, [_pose(r, k, c)])
            sel = r["masks"][k]
            np.testing.assert_allclose(r["depth"][sel], z[sel], atol=1e-4)


def _pose(r: dict, k: int, c: int):
    return (c + 1, Rotation.from_matrix(r["R"][k]).as_rotvec(), r["t"][k] * 1000)


@pytest.mark.parametrize(
    "options,count",
    [({}, 4), ({"min_visib_fract": 0.95}, 3), ({"obj_ids": [2]}, 2), ({"min_visib_fract": 1.0}, 3)],
)
def test_target_counts_are_the_records_objects_per_class(bop_root, options, count):
    """The counts the training refuses an empty split by and names a class without a target
    by, read from the scene JSON alone."""
    ds = BOPDataset(bop_root, "test", masks=False, **options)
    labels = np.concatenate([ds[i]["labels"] for i in range(len(ds))])
    np.testing.assert_array_equal(
        ds.target_counts(), np.bincount(labels, minlength=len(ds.obj_ids))
    )
    assert ds.target_counts().sum() == count


def test_selection_options(bop_root, tmp_path):
    assert BOPDataset(bop_root, "test", scenes=[2]).image_ids == [(2, 0)]
    assert BOPDataset(bop_root, "test", image_ids=[(1, 2), (2, 0)]).image_ids == [(1, 2), (2, 0)]
    targets = tmp_path / "test_targets_bop19.json"
    targets.write_text(json.dumps([dict(scene_id=1, im_id=0, obj_id=1, inst_count=1),
                                   dict(scene_id=1, im_id=0, obj_id=2, inst_count=1)]))  # fmt: skip
    assert read_targets(targets) == [(1, 0)]
    assert BOPDataset(bop_root, "test", image_ids=targets).image_ids == [(1, 0)]
    with pytest.raises(DatasetError, match=r"1 requested images not found.*\(1, 7\)"):
        BOPDataset(bop_root, "test", image_ids=[(1, 7)])
    empty = tmp_path / "empty_targets.json"
    empty.write_text("[]")  # an empty selection was an empty dataset, an error at the loader
    for ids in ([], empty):
        with pytest.raises(DatasetError, match=r"\(config.data.image_ids\): no image listed"):
            BOPDataset(bop_root, "test", image_ids=ids)
    strict = BOPDataset(bop_root, "test", min_visib_fract=0.95)
    np.testing.assert_array_equal(strict[0]["labels"], [1])  # the occluded can is dropped
    only_box = BOPDataset(bop_root, "test", obj_ids=[2], class_names=["cracker"])
    assert only_box.class_names == ["cracker"] and only_box.models["points"].shape[0] == 1
    np.testing.assert_array_equal(only_box[0]["labels"], [0])
    assert len(only_box[3]["labels"]) == 0  # scene 2 holds only obj 1
    full = BOPDataset(bop_root, "test", box="full")[0]
    vis = BOPDataset(bop_root, "test")[0]
    assert np.all(full["boxes"][:, :2] <= vis["boxes"][:, :2])
    assert np.all(full["boxes"][:, 2:] >= vis["boxes"][:, 2:])
    assert (full["boxes"][0] != vis["boxes"][0]).any()  # the occluded can's amodal box is larger
    with pytest.raises(DatasetError, match=r"box='amodal' \(config\.data\.box\): expected one"):
        BOPDataset(bop_root, "test", box="amodal")
    # The symmetric objects named instead of models_info.json's (the can's continuous symmetry).
    chosen = BOPDataset(bop_root, "test", symmetric_obj_ids=[2]).models["symmetric"]
    np.testing.assert_array_equal(chosen, [False, True])
    with pytest.raises(DatasetError, match=r"symmetric obj_ids \[7\] requested but absent"):
        BOPDataset(bop_root, "test", symmetric_obj_ids=[2, 7])
    with pytest.raises(DatasetError, match=r"class_names\) = 'can' is not a file: give a list"):
        BOPDataset(bop_root, "test", class_names="can")


# ---- bad input -------------------------------------------------------------------------------


@pytest.fixture
def broken(bop_root, tmp_path) -> pathlib.Path:
    root = tmp_path / "broken"
    shutil.copytree(bop_root, root, symlinks=True)
    return root


def test_scenes_without_depth_are_rgb_only(broken, ds, caplog):
    """An RGB-only BOP dataset (no depth/, no depth_scale) failed on the first depth file; its
    records now carry no valid depth pixel, and the split says it has none."""
    for folder in (broken / "test").glob("*/depth"):
        shutil.rmtree(folder)
    _edit(_scene(broken, "camera"), lambda d: [entry.pop("depth_scale") for entry in d.values()])
    with caplog.at_level("INFO", logger="transpose_jax.data.bop"):
        rgb = BOPDataset(broken, "test", class_names=ds.class_names)
    assert "2 of 2 scenes have no depth/ folder (first 000001)" in caplog.text
    assert rgb.scenes_without_depth[0] == 1 and not rgb.has_depth and ds.has_depth
    for i in range(len(ds)):
        full, record = ds[i], rgb[i]
        assert record["depth"].shape == full["depth"].shape and not record["depth"].any()
        for key in ("labels", "R", "t", "boxes", "visib_fract", "image"):
            np.testing.assert_array_equal(record[key], full[key])


def test_records_without_masks_read_no_mask_file(broken, ds):
    """masks=False (the training pipeline's reader): the same record without ``masks``, and the
    mask_visib PNGs are never opened."""
    for folder in (broken / "test").glob("*/mask_visib"):
        shutil.rmtree(folder)
    light = BOPDataset(broken, "test", class_names=ds.class_names, masks=False)
    for i in range(len(ds)):
        full, record = ds[i], light[i]
        assert "masks" not in record and set(full) - set(record) == {"masks"}
        for key in ("labels", "R", "t", "boxes", "visib_fract", "depth", "image"):
            np.testing.assert_array_equal(record[key], full[key])
    with pytest.raises(DatasetError, match="mask_visib"):
        BOPDataset(broken, "test")[0]


def _scene(root: pathlib.Path, name: str) -> pathlib.Path:
    return root / "test" / "000001" / f"scene_{name}.json"


def _edit(path: pathlib.Path, fn) -> None:
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def test_bad_images(broken):
    rgb = broken / "test" / "000001" / "rgb" / "000000.png"
    rgb.write_bytes(rgb.read_bytes()[:100])
    with pytest.raises(DatasetError, match=r"rgb/000000\.png: cannot decode the image"):
        BOPDataset(broken, "test")[0]
    rgb.unlink()
    with pytest.raises(DatasetError, match=r"rgb/000000\.png: image file not found"):
        BOPDataset(broken, "test")[0]
    depth = broken / "test" / "000001" / "depth" / "000002.png"
    cv2.imwrite(str(depth), np.zeros((H, W), np.uint8))
    with pytest.raises(
        DatasetError, match=r"depth/000002\.png: depth PNG dtype is uint8, expected uint16"
    ):
        BOPDataset(broken, "test")[2]
    cv2.imwrite(str(depth), np.zeros((H, W + 1), np.uint16))
    with pytest.raises(
        DatasetError, match=r"depth/000002\.png: depth is 120x161 \(HxW\), expected 120x160"
    ):
        BOPDataset(broken, "test")[2]
    cv2.imwrite(str(depth), np.zeros((H, W), np.uint16))
    (broken / "test" / "000001" / "mask_visib" / "000002_000000.png").unlink()
    with pytest.raises(DatasetError, match=r"000002_000000\.png: mask_visib file not found"):
        BOPDataset(broken, "test")[2]


def test_grey_images_and_tif_depth_of_itodd(broken, ds):
    """ITODD's layout (bop_toolkit dataset_params: im_modalities ["gray", "depth"], .tif for
    both): gray/<im>.tif and depth/<im>.tif, read as the rgb/ + depth/*.png scene. The reader
    looked in rgb/ only and refused every ITODD image as not found."""
    scene = broken / "test" / "000001"
    (scene / "gray").mkdir()
    for path in (scene / "rgb").iterdir():
        grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(str(scene / "gray" / f"{path.stem}.tif"), grey)
    shutil.rmtree(scene / "rgb")
    for path in (scene / "depth").iterdir():
        cv2.imwrite(str(path.with_suffix(".tif")), cv2.imread(str(path), cv2.IMREAD_UNCHANGED))
        path.unlink()
    itodd = BOPDataset(broken, "test", class_names=ds.class_names)
    for i in range(3):
        r, expected = itodd[i], ds[i]
        assert r["image"].shape == (H, W, 3) and r["image"].dtype == np.uint8
        assert (r["image"] == r["image"][..., :1]).all()  # grey over the three channels
        np.testing.assert_array_equal(r["depth"], expected["depth"])
        for key in ("labels", "R", "t", "boxes", "masks", "visib_fract"):
            np.testing.assert_array_equal(r[key], expected[key])
    (scene / "gray" / "000000.tif").unlink()
    with pytest.raises(DatasetError, match=r"rgb/000000\.png: image file not found \(also tried "
                       r"\.jpg, \.jpeg, \.tif, and the same in gray/\)"):  # fmt: skip
        itodd[0]
    (scene / "depth" / "000002.tif").unlink()
    with pytest.raises(DatasetError, match=r"depth/000002\.png: depth file not found"):
        itodd[2]


def test_bad_scene_json(broken):
    _edit(_scene(broken, "gt"), lambda d: d["2"][0].pop("cam_t_m2c"))
    with pytest.raises(
        DatasetError, match=r"scene_gt\.json: image 2, gt 0 missing field 'cam_t_m2c'"
    ):
        BOPDataset(broken, "test")[2]
    _edit(_scene(broken, "camera"), lambda d: d["2"].pop("depth_scale"))
    with pytest.raises(
        DatasetError, match=r"scene_camera\.json: image 2 missing field 'depth_scale'"
    ):
        BOPDataset(broken, "test")[2]
    _edit(_scene(broken, "camera"), lambda d: d["0"].update(cam_K=d["0"]["cam_K"][:8]))
    with pytest.raises(
        DatasetError,
        match=r"scene_camera\.json: image 0 field 'cam_K' has shape \(8,\), expected \(3, 3\)",
    ):
        BOPDataset(broken, "test")[0]
    _edit(
        _scene(broken, "gt"),
        lambda d: d["1"].append(dict(obj_id=7, cam_R_m2c=[1] * 9, cam_t_m2c=[0, 0, 1])),
    )
    _edit(_scene(broken, "gt_info"), lambda d: d["1"].append(d["0"][0]))
    with pytest.raises(
        DatasetError,
        match=r"scene_gt\.json: image 1, gt 0 has obj_id 7, absent from .*models_info\.json",
    ):
        BOPDataset(broken, "test")[1]
    _edit(_scene(broken, "gt_info"), lambda d: d["1"].pop())
    with pytest.raises(
        DatasetError, match=r"scene_gt_info\.json: image 1 has 0 entries but .*scene_gt\.json has 1"
    ):
        BOPDataset(broken, "test")[1]
    _scene(broken, "gt_info").write_text("{not json")
    with pytest.raises(DatasetError, match=r"scene_gt_info\.json: malformed JSON"):
        BOPDataset(broken, "test")
    _scene(broken, "gt_info").unlink()
    with pytest.raises(DatasetError, match=r"scene_gt_info\.json: file not found"):
        BOPDataset(broken, "test")


def test_bad_models(broken, caplog):
    with pytest.raises(DatasetError, match=r"models_info\.json: obj_id 9 requested but absent"):
        BOPDataset(broken, "test", obj_ids=[1, 9])
    _edit(broken / "models" / "models_info.json", lambda d: d["2"].pop("diameter"))
    with pytest.raises(DatasetError, match=r"models_info\.json: obj_id 2 missing field 'diameter'"):
        _ = BOPDataset(broken, "test").models
    # A diameter 1000 times the model's span: a PLY in metres, or a wrong models_info entry.
    _edit(broken / "models" / "models_info.json", lambda d: d["2"].update(diameter=1.5e5))
    with pytest.raises(DatasetError, match=r"obj_000002\.ply: the model spans .* mm .*"
                       r"diameter 1\.5e\+05 mm: BOP models are in millimetres"):  # fmt: skip
        _ = BOPDataset(broken, "test").models
    # A dataset written in metres throughout: its diameters read as objects under a millimetre
    # (the models and poses agree with them, so only the size gives it away).
    _edit(broken / "models" / "models_info.json", lambda d: d["2"].update(diameter=0.078))
    message = (r"models_info\.json: obj_id 2 field 'diameter' is 0\.078 mm, an object under "
               r"1 mm across: .* multiply all three by 1000")  # fmt: skip
    with pytest.raises(DatasetError, match=message):
        _ = BOPDataset(broken, "test").models
    # ... in centimetres: a warning (small real objects exist), before the model's span refuses
    _edit(broken / "models" / "models_info.json", lambda d: d["2"].update(diameter=7.8))
    with caplog.at_level(logging.WARNING, logger="transpose_jax.data.bop"):
        with pytest.raises(DatasetError, match=r"obj_000002\.ply: the model spans"):
            _ = BOPDataset(broken, "test").models
    assert (
        "obj_id 2 field 'diameter' is 7.8 mm, an object under 10 mm across: if the dataset is "
        "written in centimetres" in caplog.text
    ), caplog.text
    flat = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]], process=False)
    (broken / "models" / "obj_000002.ply").unlink()  # a link to the shared sample: not through it
    flat.export(broken / "models" / "obj_000002.ply")
    with pytest.raises(DatasetError, match=r"obj_000002\.ply: every triangle of the model has "):
        _ = BOPDataset(broken, "test", obj_ids=[2]).models
    (broken / "models" / "obj_000001.ply").unlink()
    with pytest.raises(DatasetError, match=r"obj_000001\.ply: model file not found"):
        _ = BOPDataset(broken, "test", obj_ids=[1]).models
    with pytest.raises(DatasetError, match=r"val: split folder not found"):
        BOPDataset(broken, "val")


def test_scene_folders_not_named_by_6_digit_ids_are_named(broken, ds, caplog):
    """Scene folders '1' or 'scene_a' were read as 000001 (not found) or skipped silently,
    leaving a split of 0 images: the split now names them; beside real scenes they are warned
    about and left out."""
    n = len(ds)
    (broken / "test" / "scene_a").mkdir()
    with caplog.at_level(logging.WARNING, logger="transpose_jax.data.bop"):
        assert len(BOPDataset(broken, "test")) == n
    assert (
        "are named by their 6-digit ids (000000, 000001, ...), 1 folder(s) here are not: "
        "['scene_a']; their images are left out" in caplog.text
    ), caplog.text
    for scene in (broken / "test").iterdir():
        if scene.name != "scene_a":
            scene.rename(scene.with_name(str(int(scene.name))))  # 000001 -> 1, 000002 -> 2
    with pytest.raises(DatasetError, match=r"test: BOP scene folders are named by their 6-digit "
                       r"ids .* here are not: \['1', '2', 'scene_a'\]; rename them"):  # fmt: skip
        BOPDataset(broken, "test")


# ---- the synthetic generator's output --------------------------------------------------------


def test_synthetic_output_round_trips(tmp_path):
    root = synthetic.generate(
        tmp_path / "fruit", preset="fruit", num_images=3, seed=0, image_size=(60, 80),
        split_fractions=(1 / 3, 1 / 3, 1 / 3), progress=False,
    )  # fmt: skip
    ds = BOPDataset(root, "train")
    assert ds.class_names == ["apple", "avocado", "banana", "lemon", "orange"]
    m = ds.models
    assert (
        m["points"].shape == (5, 2048, 3)
        and 0.05 < m["diameter"].min() < m["diameter"].max() < 0.25
    )
    r = ds[0]
    assert len(r["labels"]) >= 1 and r["image"].shape == (60, 80, 3)
    assert (r["depth"] > 0).mean() > 0.9  # the ground plane makes depth dense
    for k, c in enumerate(r["labels"]):
        cam = m["points"][c] @ r["R"][k].T + r["t"][k]
        uvw = cam @ r["K"].T
        u, v = np.round(uvw[:, :2] / uvw[:, 2:]).astype(int).T
        inside = (u >= 0) & (u < 80) & (v >= 0) & (v < 60)
        hit = np.zeros(len(u), bool)
        hit[inside] = r["masks"][k][v[inside], u[inside]]
        frac, visib = hit.mean(), r["visib_fract"][k]
        print(f"synthetic {ds.class_names[c]}: in-mask {frac:.3f}, visib_fract {visib:.3f}")
        assert frac > 0.5 * visib
        # Depth on the visible mask equals the posed model surface (ray cast), to the PNG's 0.1 mm.
        _, (z,) = _render({c + 1: m["meshes"][c]}, [_pose(r, k, c)], K=r["K"], hw=(60, 80))
        sel = r["masks"][k] & np.isfinite(z)
        assert sel.mean() > 0.9 * r["masks"][k].mean()
        assert np.median(np.abs(r["depth"][sel] - z[sel])) < 2e-4


# ---- hand-made datasets: non-numeric fields, units, rotations, missing entries ---------------


def _info_path(root: pathlib.Path) -> pathlib.Path:
    return root / "models" / "models_info.json"


def test_non_numeric_fields_name_the_file_and_field(broken):
    """Each of these was a bare ``ValueError: invalid literal for int()`` / ``could not convert
    string to float`` that named neither the file nor the field."""
    info = json.loads(_info_path(broken).read_text())
    _info_path(broken).write_text(json.dumps({"obj_1": info["1"], "2": info["2"]}))
    with pytest.raises(DatasetError, match=r"models_info\.json: key 'obj_1' is not an obj_id"):
        BOPDataset(broken, "test")
    _info_path(broken).write_text(json.dumps(info))
    _edit(_info_path(broken), lambda d: d["2"].update(diameter="84mm"))
    with pytest.raises(
        DatasetError, match=r"models_info\.json: obj_id 2 field 'diameter' is '84mm', expected a"
    ):
        _ = BOPDataset(broken, "test").models
    _info_path(broken).write_text(json.dumps(info))
    _edit(_scene(broken, "gt_info"), lambda d: d["2"][0].update(visib_fract="high"))
    with pytest.raises(
        DatasetError,
        match=r"scene_gt_info\.json: image 2, gt 0 field 'visib_fract' is 'high', expected a",
    ):
        BOPDataset(broken, "test")[2]
    _edit(_scene(broken, "gt"), lambda d: d["2"][0].update(obj_id="apple"))
    with pytest.raises(
        DatasetError, match=r"scene_gt\.json: image 2, gt 0 field 'obj_id' is 'apple', expected"
    ):
        BOPDataset(broken, "test")[2]
    _edit(_scene(broken, "camera"), lambda d: d.update(x=d.pop("2")))
    with pytest.raises(DatasetError, match=r"scene_camera\.json: key 'x' is not an image id"):
        BOPDataset(broken, "test")
    # a digit int() does not read (str.isdigit takes it): a bare ValueError naming no file before
    _edit(_scene(broken, "camera"), lambda d: d.update({"2²": d.pop("x")}))
    with pytest.raises(DatasetError, match=r"scene_camera\.json: key '2²' is not an image id"):
        BOPDataset(broken, "test")


def test_json_and_lists_saved_by_windows_editors_read(broken, ds, tmp_path):
    """A scene_gt.json with a UTF-8 byte-order mark was "malformed JSON"; a UTF-16 frame list a
    bare UnicodeDecodeError. Both read as their UTF-8 originals."""
    gt = _scene(broken, "gt")
    gt.write_bytes(b"\xef\xbb\xbf" + gt.read_bytes())
    np.testing.assert_array_equal(BOPDataset(broken, "test")[0]["labels"], ds[0]["labels"])
    listed = tmp_path / "keyframe.txt"
    listed.write_text("0001/000000\n0001/000002\n", encoding="utf-16")
    assert list(read_frame_list(listed)) == [(1, 0), (1, 2)]


def test_image_missing_from_scene_camera_is_refused(broken):
    """Image 2 of scene 1 in scene_gt.json (one object) and rgb/ but not in scene_camera.json:
    it and its objects used to drop out of the dataset without a word."""
    _edit(_scene(broken, "camera"), lambda d: d.pop("2"))
    with pytest.raises(
        DatasetError,
        match=r"000001/scene_gt\.json: 1 image id\(s\) absent from .*000001/scene_camera\.json, "
        r"first \[2\]",
    ):
        BOPDataset(broken, "test")


def test_flat_image_ids_are_refused(bop_root):
    """``data.image_ids=[0, 1]`` (image ids without their scene) was ``TypeError: cannot unpack
    non-iterable int object``."""
    with pytest.raises(
        DatasetError, match=r"config\.data\.image_ids\): entry 0 is 0, expected a \(scene_id, im_id"
    ):
        BOPDataset(bop_root, "test", image_ids=[0, 1])
    with pytest.raises(DatasetError, match=r"entry 0 is '10'"):
        BOPDataset(bop_root, "test", image_ids=["10"])  # a string unpacked to ('1', '0')


def test_translation_in_metres_is_refused(broken):
    def to_metres(d: dict) -> None:  # object 2 of image 0, 750 mm away, written as 0.75
        d["0"][1]["cam_t_m2c"] = [v / 1000 for v in d["0"][1]["cam_t_m2c"]]

    _edit(_scene(broken, "gt"), to_metres)
    with pytest.raises(
        DatasetError,
        match=r"000001/scene_gt\.json: image 0, gt 1 field 'cam_t_m2c' = \[0\.03, 0\.0, 0\.75\] "
        r"puts the object 0\.7506 mm from the camera.*cam_t_m2c is in mm in BOP",
    ):
        BOPDataset(broken, "test")[0]


@pytest.mark.parametrize("pose", ["inverse", "z flipped"])
def test_a_pose_behind_the_camera_is_refused(broken, ds, pose):
    """A camera-to-model pose written as cam_R_m2c / cam_t_m2c (or t with z's sign flipped) put
    the object behind the camera; nothing behind it projects, so the box and depth checks
    passed it over and it read as a target."""
    original = ds[0]

    def behind(d: dict) -> None:
        R, t = np.reshape(d["0"][1]["cam_R_m2c"], (3, 3)), np.asarray(d["0"][1]["cam_t_m2c"])
        if pose == "inverse":
            d["0"][1].update(cam_R_m2c=R.T.ravel().tolist(), cam_t_m2c=(-R.T @ t).tolist())
        else:
            d["0"][1]["cam_t_m2c"] = [t[0], t[1], -t[2]]

    _edit(_scene(broken, "gt"), behind)
    with pytest.raises(
        DatasetError,
        match=r"000001/scene_gt\.json: image 0, gt 1 fields 'cam_R_m2c', 'cam_t_m2c' .* put the "
        r"whole object behind the camera .*a camera-to-model pose needs inverting",
    ):
        BOPDataset(broken, "test")[0]
    assert len(original["labels"]) == 2  # both objects read as they were written


def test_a_transposed_rotation_is_refused(broken, ds):
    """The cracker box's cam_R_m2c written transposed (column by column) is still a rotation and
    its image's extent still holds bbox_visib and matches bbox_obj to the boxes' slack, but part
    of its mask falls outside that image: one error naming the mask, the file and the entry."""

    def transposed(d: dict) -> None:
        R = np.reshape(d["0"][1]["cam_R_m2c"], (3, 3))
        d["0"][1]["cam_R_m2c"] = R.T.ravel().tolist()

    _edit(_scene(broken, "gt"), transposed)
    with pytest.raises(
        DatasetError,
        match=r"000001/mask_visib/000000_000001\.png: \d+% of the mask_visib PNG's pixels lie "
        r"over \d+ px outside the model's image at its pose \(.*000001/scene_gt\.json image 0, "
        r"gt 1 fields 'cam_R_m2c', 'cam_t_m2c' .*cam_R_m2c written transposed",
    ):
        BOPDataset(broken, "test")[0]
    light = BOPDataset(broken, "test", masks=False)[0]  # without masks: not seen
    np.testing.assert_allclose(light["R"][1], ds[0]["R"][1].T)


@pytest.mark.parametrize(
    "R, match",
    [
        (1000 * np.eye(3), r"not a rotation matrix: max \|R Rᵀ - I\| = 1e\+06"),
        (np.diag([1.0, 1.0, -1.0]), r"not a rotation matrix \(a reflection: det -1\)"),
    ],
)
def test_non_rotation_is_refused(broken, R, match):
    _edit(_scene(broken, "gt"), lambda d: d["2"][0].update(cam_R_m2c=R.ravel().tolist()))
    with pytest.raises(
        DatasetError, match=r"scene_gt\.json: image 2, gt 0 field 'cam_R_m2c' is " + match
    ):
        BOPDataset(broken, "test")[2]


def test_rotation_rounded_in_json_is_accepted(broken, ds):
    """A true rotation written with 5 decimals (coarser than BOP's) still reads."""

    def rounded(d: dict) -> None:
        d["2"][0]["cam_R_m2c"] = np.round(d["2"][0]["cam_R_m2c"], 5).tolist()

    _edit(_scene(broken, "gt"), rounded)
    np.testing.assert_allclose(BOPDataset(broken, "test")[2]["R"], ds[2]["R"], atol=1e-5)


@pytest.mark.parametrize(
    "cam_K, match",
    [
        ([0.0] * 9, r"the bottom row is \[0\.0, 0\.0, 0\.0\], expected \[0, 0, 1\]"),
        (K.T.ravel().tolist(), r"the matrix looks transposed \(MATLAB"),
        ([-266.7, 0, 78.2, 0, 266.9, 60.3, 0, 0, 1], r"fx = -266\.7 and fy = 266\.9 must be > 0"),
    ],
)
def test_bad_cam_K_is_refused(broken, cam_K, match):
    _edit(_scene(broken, "camera"), lambda d: d["2"].update(cam_K=cam_K))
    with pytest.raises(
        DatasetError,
        match=r"scene_camera\.json: image 2 field 'cam_K' is not a valid camera matrix \(.*"
        + match,
    ):
        BOPDataset(broken, "test")[2]


# ---- annotations checked against each other and against the depth ----------------------------


def _write_targets(path: pathlib.Path, entries: list[tuple]) -> pathlib.Path:
    keys = ("scene_id", "im_id", "obj_id", "inst_count")
    path.write_text(json.dumps([dict(zip(keys, e, strict=False)) for e in entries]))
    return path


def test_targets_file_selects_its_objects(broken, tmp_path):
    """BOP's targets list (scene_id, im_id, obj_id, inst_count): in that image only those
    objects, each's inst_count most visible instances. It used to select the images alone."""

    def second_box(d: dict) -> None:  # image 0 gets a second, half-hidden cracker box (gt 2)
        d["0"].append(dict(d["0"][1], visib_fract=0.5))

    _edit(_scene(broken, "gt"), lambda d: d["0"].append(d["0"][1]))
    _edit(_scene(broken, "gt_info"), second_box)
    masks = broken / "test" / "000001" / "mask_visib"
    shutil.copy(masks / "000000_000001.png", masks / "000000_000002.png")
    for entries, labels, fracs in [
        ([(1, 0, 1, 1)], [0], [0.53]),  # the can only
        ([(1, 0, 2, 1)], [1], [1.0]),  # the more visible box
        ([(1, 0, 2, 2), (1, 0, 1, 1)], [0, 1, 1], [0.53, 1.0, 0.5]),  # all, in gt order
        ([(1, 0, 2)], [1, 1], [1.0, 0.5]),  # no inst_count: every instance
        ([(1, 0)], [0, 1, 1], [0.53, 1.0, 0.5]),  # no obj_id: every object
    ]:
        ds = BOPDataset(broken, "test", image_ids=_write_targets(tmp_path / "t.json", entries))
        r = ds[0]
        assert ds.image_ids == [(1, 0)] and ds.target_counts().sum() == len(labels)
        np.testing.assert_array_equal(r["labels"], labels)
        np.testing.assert_allclose(r["visib_fract"], fracs, atol=0.01)
    # A visibility threshold on top of the targets file shrank the scored set silently; one
    # that keeps every listed object passes.
    every = _write_targets(tmp_path / "t.json", [(1, 0, 2, 2), (1, 0, 1, 1)])
    assert (
        BOPDataset(broken, "test", image_ids=every, min_visib_fract=0.4).target_counts().sum() == 3
    )
    left_out = r"t\.json: min_visib_fract=0\.52 \(config\.eval\.min_visib_fract when evaluating\)"
    with pytest.raises(DatasetError, match=left_out + " leaves out 1 of the 3 objects"):
        BOPDataset(broken, "test", image_ids=every, min_visib_fract=0.52)
    # (scene, image) pairs keep every object of their images, as before.
    pairs = BOPDataset(broken, "test", image_ids=[(1, 0), (1, 2)])
    np.testing.assert_array_equal(pairs[0]["labels"], [0, 1, 1])
    for entries, match in [
        (
            [(1, 0, 2, 1), (1, 0, 2, 1)],
            r"entry 1 repeats \(scene_id, im_id, obj_id\) = \(1, 0, 2\)",
        ),
        ([(1, 0, 2, 0)], r"entry 0 field 'inst_count' is 0, expected an integer ≥ 1"),
        ([(1, 0, 9, 1)], r"\(scene_id, im_id\) = \(1, 0\) lists obj_id 9, absent from"),
        # More instances than scene_gt.json annotates: another dataset's or split's file, whose
        # listed objects were dropped without a word (here: 1 can; none in image 2).
        (
            [(1, 0, 2, 1), (1, 0, 1, 2)],
            r"\(scene_id, im_id\) = \(1, 0\) lists inst_count 2 of obj_id 1, but .*scene_gt\.json "
            r"annotates 1 instance\(s\) of it in image 0 \(objects there: \[1, 2\]\)",
        ),
        (
            [(1, 2, 1, 1)],
            r"\(scene_id, im_id\) = \(1, 2\) lists inst_count 1 of obj_id 1, .*annotates 0 .*"
            r"objects there: \[2\]",
        ),
    ]:
        with pytest.raises(DatasetError, match=r"t\.json: " + match):
            BOPDataset(broken, "test", image_ids=_write_targets(tmp_path / "t.json", entries))


def test_class_names_mistakes_name_the_option(bop_root, tmp_path):
    """``data.class_names=('a',)`` for two obj_ids was a bare ValueError; a path was refused
    although the README names classes.json as a source of names: it is read now."""
    with pytest.raises(
        DatasetError,
        match=r"class_names \(config\.data\.class_names\) has 1 names for the 2 obj_ids \[1, 2\]",
    ):
        BOPDataset(bop_root, "test", class_names=("a",))
    names = tmp_path / "classes.json"
    names.write_text(json.dumps({"1": "can", "2": "cracker"}))
    assert BOPDataset(bop_root, "test", class_names=str(names)).class_names == ["can", "cracker"]
    assert BOPDataset(bop_root, "test", obj_ids=[2], class_names=names).class_names == ["cracker"]
    with pytest.raises(DatasetError, match=r"class_names\) = '.*nope\.json' is not a file"):
        BOPDataset(bop_root, "test", class_names=str(tmp_path / "nope.json"))
    names.write_text(json.dumps(["can", "cracker"]))
    with pytest.raises(DatasetError, match=r"classes\.json: expected an object"):
        BOPDataset(bop_root, "test", class_names=names)
    with pytest.raises(
        DatasetError, match=r"config\.data\.obj_ids: entry 1 field 'obj_ids' is 'b'"
    ):
        BOPDataset(bop_root, "test", obj_ids=[1, "b"])
    with pytest.raises(DatasetError, match=r"obj_ids \(config\.data\.obj_ids\) = \[2, 2\] names"):
        BOPDataset(bop_root, "test", obj_ids=[2, 2])
    with pytest.raises(
        DatasetError, match=r"class_names\): obj_ids 1 and 2 are both named 'can': give each"
    ):
        BOPDataset(bop_root, "test", class_names=("can", "can"))
    names.write_text(json.dumps({"1": "fruit", "2": "fruit"}))
    with pytest.raises(DatasetError, match=r"classes\.json: obj_ids 1 and 2 are both named"):
        BOPDataset(bop_root, "test", class_names=names)


def test_a_classes_json_without_some_obj_ids_names_them(bop_root, tmp_path, caplog):
    names = tmp_path / "classes.json"
    names.write_text(json.dumps({"2": "cracker"}))
    with caplog.at_level(logging.WARNING, logger="transpose_jax.data.bop"):
        ds = BOPDataset(bop_root, "test", class_names=names)
    assert ds.class_names == ["obj_000001", "cracker"]
    assert "classes.json names no class for obj_ids [1]: they are named obj_XXXXXX" in caplog.text


@pytest.mark.parametrize("masks", [True, False])
def test_wrong_depth_scale_is_refused(broken, masks):
    """depth_scale 1 where 0.1 is right read every depth 10 times too far, silently."""
    _edit(_scene(broken, "camera"), lambda d: d["0"].update(depth_scale=1.0))
    region = "visible masks" if masks else r"visible boxes \(bbox_visib\)"
    with pytest.raises(
        DatasetError,
        match=r"000001/scene_camera\.json: image 0 field 'depth_scale' = 1 disagrees with the "
        rf"poses: the median depth inside the objects' {region} is (9\.\d+|10\.\d), 9\.\d+ times "
        r"their distance.* about 0\.1\d* would agree",
    ):
        BOPDataset(broken, "test", masks=masks)[0]
    _edit(_scene(broken, "camera"), lambda d: d["0"].update(depth_scale=0.01))
    with pytest.raises(DatasetError, match=r"'depth_scale' = 0\.01 .* is 0\.09\d+, 0\.09\d+"):
        BOPDataset(broken, "test", masks=masks)[0]


def test_a_depth_ratio_of_a_unit_names_the_poses_units():
    """Depth 1000 (or 10) times the poses' distance is what poses and models in metres (or cm)
    give with a right depth_scale: the error says so before it suggests another depth_scale."""
    assert "written in metres instead of millimetres" in consistency.units_hint(1020.0)
    assert "written in centimetres instead of millimetres" in consistency.units_hint(9.6)
    assert consistency.units_hint(3.0) == "" and consistency.units_hint(1.0) == ""


def test_depth_check_needs_every_object_to_disagree(broken, ds):
    """Depth that misses one object (here the can's, 5 times too far) or has no valid value on
    it passes while another object agrees; the right depth_scale passes every record."""
    path = broken / "test" / "000001" / "depth" / "000000.png"
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    can, box = ds[0]["masks"]
    far = raw.copy()
    far[can] *= 5
    cv2.imwrite(str(path), far)
    np.testing.assert_array_equal(BOPDataset(broken, "test")[0]["labels"], [0, 1])
    cv2.imwrite(str(path), np.where(can, 0, raw).astype(np.uint16))
    assert BOPDataset(broken, "test")[0]["depth"][can].max() == 0
    far[box] = np.minimum(far[box].astype(np.int64) * 5, 65535)
    cv2.imwrite(str(path), far)
    with pytest.raises(DatasetError, match=r"'depth_scale' = 0\.1 disagrees .* is [45]\.\d+, "):
        BOPDataset(broken, "test")[0]


def test_inconsistent_annotations_are_refused(broken):
    """A visib_fract in percent, boxes written as [x1, y1, x2, y2] and a blank mask_visib PNG
    of a visible object were all read without a word."""
    info = json.loads(_scene(broken, "gt_info").read_text())
    _edit(_scene(broken, "gt_info"), lambda d: d["0"][0].update(visib_fract=53.1))
    with pytest.raises(
        DatasetError,
        match=r"scene_gt_info\.json: image 0, gt 0 field 'visib_fract' is 53\.1, expected a "
        r"fraction in \[0, 1\]",
    ):
        BOPDataset(broken, "test", masks=False).target_counts().sum()

    def xyxy(field: str):
        x, y, w, h = info["0"][0][field]  # the can: [50, 44, 19, 40] visible, [50, 44, 35, 41]
        return lambda d: d.update({"0": [dict(info["0"][0], **{field: [x, y, x + w, y + h]}),
                                         info["0"][1]]})  # fmt: skip

    _edit(_scene(broken, "gt_info"), xyxy("bbox_visib"))
    with pytest.raises(
        DatasetError,
        match=r"image 0, gt 0 field 'bbox_visib' = \[50\.0, 44\.0, 69\.0, 84\.0\] spans x "
        r"50\.\.119, y 44\.\.128, outside the 160x120 \(WxH\) image",
    ):
        BOPDataset(broken, "test", masks=False)[0]
    # bbox_obj is the model's image at its pose; checked where given, whichever box is read
    _edit(_scene(broken, "gt_info"), xyxy("bbox_obj"))
    for box in ("full", "visible"):
        with pytest.raises(
            DatasetError,
            match=r"image 0, gt 0 field 'bbox_obj' = \[50\.0, 44\.0, 85\.0, 85\.0\] spans x "
            r"50\.\.135, y 44\.\.129, but the model's image at its pose spans x 49\.5\.\.85\.3, "
            r"y 43\.6\.\.85\.1 \(0\.488 times as large.* or the box is \[x1, y1, x2, y2\]",
        ):
            BOPDataset(broken, "test", box=box)[0]
    _edit(_scene(broken, "gt_info"), lambda d: [e.pop("bbox_obj") for e in d["0"]])
    assert len(BOPDataset(broken, "test")[0]["labels"]) == 2  # bbox_visib needs no other
    mask = broken / "test" / "000001" / "mask_visib" / "000002_000000.png"
    cv2.imwrite(str(mask), np.zeros((H, W), np.uint8))
    with pytest.raises(
        DatasetError,
        match=r"mask_visib/000002_000000\.png: the mask_visib PNG has no visible pixel, but .*"
        r"image 2, gt 0 gives visib_fract 1, bbox_visib \[65\.0, 25\.0, 26\.0, 60\.0\], "
        r"px_count_visib 1155",
    ):
        BOPDataset(broken, "test")[2]


def test_a_box_that_is_not_its_masks_extent_is_refused(broken):
    """bbox_visib is calc_2d_bbox of mask_visib: one written +1 wide passes, one 4 px off (here
    shifted right, inside the image and the object's reach, which the other checks let through)
    is refused naming both; without masks it is not compared."""
    info = json.loads(_scene(broken, "gt_info").read_text())
    x, y, w, h = info["0"][0]["bbox_visib"]  # the can: [50, 44, 19, 40]

    def with_box(box):
        return lambda d: d.update({"0": [dict(info["0"][0], bbox_visib=box), info["0"][1]]})

    _edit(_scene(broken, "gt_info"), with_box([x, y, w + 1, h + 1]))
    assert len(BOPDataset(broken, "test")[0]["labels"]) == 2
    _edit(_scene(broken, "gt_info"), with_box([x + 4, y, w, h]))
    with pytest.raises(
        DatasetError,
        match=r"image 0, gt 0 field 'bbox_visib' = \[54\.0, 44\.0, 19\.0, 40\.0\] is not the "
        r"extent of its mask .*mask_visib/000000_000000\.png, \[50, 44, 19, 40\]",
    ):
        BOPDataset(broken, "test")[0]
    assert len(BOPDataset(broken, "test", masks=False)[0]["labels"]) == 2


def test_the_projected_extent_of_the_hull_is_the_models_image():
    """The box checks' bound is the image of the model itself: the convex hull's vertices
    project to the same extent as a dense sample of the solid (to 0.5 px here), and a model
    reaching the camera's plane has no bounded image."""
    from transpose_jax.data.models import hull_points

    rng = np.random.default_rng(0)
    solid = rng.uniform(-1, 1, (200000, 3)) * [40.0, 25.0, 60.0] + [80.0, 0.0, 0.0]  # off-centre
    R = Rotation.from_rotvec([0.4, -0.3, 1.1]).as_matrix()
    for t in ([0.0, 0.0, 600.0], [-150.0, 90.0, 400.0]):
        extent = projected_extent(hull_points(solid), R, np.asarray(t), K, near=1.0)
        uv = (solid @ R.T + t) @ K.T
        uv = uv[:, :2] / uv[:, 2:]
        np.testing.assert_allclose(extent, np.r_[uv.min(0), uv.max(0)], atol=0.5)
    assert projected_extent(hull_points(solid), R, np.zeros(3), K, near=1.0) is None


def test_an_amodal_box_must_be_the_models_image():
    """bbox_obj within slack of the model's image passes, also where it stops at the image's
    border (writers that clip it); one off by more (a translation in cm: the image 10 times as
    large) is refused."""
    extent = np.array([-20.0, 10.0, 50.0, 60.0])  # the object runs past the left border
    hw = (80, 100)
    _check_amodal_box(np.array([-20.0, 10.0, 70.0, 50.0]), extent, hw, file="f", where="w")
    _check_amodal_box(np.array([0.0, 10.0, 50.0, 50.0]), extent, hw, file="f", where="w")
    with pytest.raises(DatasetError, match=r"'bbox_obj' = \[5\.0, 10\.0, 45\.0, 50\.0\] "):
        _check_amodal_box(np.array([5.0, 10.0, 45.0, 50.0]), extent, hw, file="f", where="w")
    with pytest.raises(DatasetError, match=r"x 10\.\.15, y 30\.\.35, .* \(14 times as large"):
        _check_amodal_box(np.array([10.0, 30.0, 5.0, 5.0]), extent, hw, file="f", where="w")


def test_a_translation_in_centimetres_is_refused_by_the_amodal_box(broken):
    """cam_t_m2c in cm puts each object 10 times too near: farther than a quarter of its
    diameter, its depth band wide enough for the true depth, so it read without a word."""
    _edit(_scene(broken, "gt"), lambda d: [
        e.update(cam_t_m2c=[v / 10 for v in e["cam_t_m2c"]]) for e in d["0"]
    ])  # fmt: skip
    with pytest.raises(DatasetError, match=r"image 0, gt 0 field 'bbox_obj' = .* times as large"
                       r".*one in centimetres puts the object 10 times too near"):  # fmt: skip
        BOPDataset(broken, "test", masks=False)[0]


def test_a_model_off_its_origin_reads(broken, ds):
    """A CAD export whose origin is a corner of the model, not its centre: the box check
    assumed every point within a diameter of the origin and refused the true boxes."""
    from transpose_jax.data.models import load_mesh

    ply = broken / "models" / "obj_000002.ply"
    vertices, faces = load_mesh(ply)  # mm
    shift = -vertices.min(0)  # the origin at the bounding box's corner
    ply.unlink()  # a link to the shared model
    header = (f"ply\nformat ascii 1.0\nelement vertex {len(vertices)}\nproperty float x\n"
              "property float y\nproperty float z\nelement face "
              f"{len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")  # fmt: skip
    ply.write_text(header + "".join(f"{x} {y} {z}\n" for x, y, z in vertices + shift)
                   + "".join(f"3 {a} {b} {c}\n" for a, b, c in faces))  # fmt: skip

    def move(d):  # the same placement: t' = t - R shift
        for entries in d.values():
            for e in entries:
                if e["obj_id"] == 2:
                    R = np.reshape(e["cam_R_m2c"], (3, 3))
                    e["cam_t_m2c"] = (np.asarray(e["cam_t_m2c"]) - R @ shift).tolist()

    _edit(_scene(broken, "gt"), move)
    moved, full = BOPDataset(broken, "test"), BOPDataset(broken, "test", box="full")
    for i in (0, 2):  # the images that show obj 2
        np.testing.assert_array_equal(moved[i]["boxes"], ds[i]["boxes"])
        assert len(full[i]["boxes"]) == len(ds[i]["boxes"])


def _write_minimal_bop(root: pathlib.Path, **scene: object) -> pathlib.Path:
    """A one-image BOP ``test`` split of JSON files only (no model or image files), with the
    scene files' entries for image 0 replaced by ``scene`` (``gt=...``, ``gt_info=...``)."""
    (root / "models").mkdir(parents=True)
    (root / "models" / "models_info.json").write_text(json.dumps({"1": {"diameter": 100.0}}))
    sdir = root / "test" / "000001"
    sdir.mkdir(parents=True)
    entries = dict(
        camera=dict(cam_K=K.ravel().tolist(), depth_scale=DEPTH_SCALE),
        gt=[dict(obj_id=1, cam_R_m2c=np.eye(3).ravel().tolist(), cam_t_m2c=[0, 0, 800])],
        gt_info=[dict(bbox_visib=[10, 10, 20, 20], bbox_obj=[10, 10, 20, 20], visib_fract=1.0)],
    )
    for name, entry in {**entries, **scene}.items():
        (sdir / f"scene_{name}.json").write_text(json.dumps({"0": entry}))
    return root


@pytest.mark.parametrize("name", ["gt", "gt_info"])
@pytest.mark.parametrize(
    "entry, found", [(None, "null"), (3, "a number"), ({"obj_id": 1}, "an object")]
)
def test_scene_entry_that_is_not_a_list_is_refused(tmp_path, name, entry, found):
    """A null, number or object for an image crashed in len() or gave a false length message."""
    root = _write_minimal_bop(tmp_path / "bop", **{name: entry})
    ds = BOPDataset(root, "test")
    match = rf"000001/scene_{name}\.json: image 0 is {found}, expected a list of objects"
    with pytest.raises(DatasetError, match=match):
        ds.target_counts().sum()
    with pytest.raises(DatasetError, match=match):
        ds[0]


def test_non_finite_mesh_vertex_is_refused(tmp_path):
    """A NaN vertex passed load_mesh (NaN areas count as non-zero) into NaN model points."""
    path = tmp_path / "obj_000001.ply"
    header = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
              "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
              "end_header\n")  # fmt: skip
    path.write_text(header + "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    assert load_mesh(path)[0].shape == (3, 3)
    path.write_text(header + "0 0 0\n1 0 0\nnan 1 0\n3 0 1 2\n")
    with pytest.raises(DatasetError, match=r"obj_000001\.ply: 1 of 3 model vertices have "
                       r"non-finite coordinates, first row 2"):  # fmt: skip
        load_mesh(path)


def test_a_ycbv_keyframe_list_selects_the_test_images(bop_root, tmp_path):
    """The YCB-Video protocol scores its 2,949 keyframes (image_sets/keyframe.txt, video/frame a
    line), and BOP ycbv's test scenes are those videos with the frame numbers as image ids: the
    list selects the images of a BOP split; found under data.root when not where it was given."""
    from transpose_jax.data import pipeline

    frames = tmp_path / "keyframe.txt"
    frames.write_text("000001/000002\n0002/0\n\n")
    assert BOPDataset(bop_root, "test", image_ids=frames).image_ids == [(1, 2), (2, 0)]
    bad = tmp_path / "bad.txt"
    bad.write_text("0001/000002\n0001-000003\n")
    with pytest.raises(DatasetError, match=r"bad\.txt:2: '0001-000003' is not a YCB-Video frame"):
        BOPDataset(bop_root, "test", image_ids=bad)
    shutil.copy(frames, bop_root / "my_keyframes.txt")
    data = dict(dataset="bop", root=str(bop_root), splits=("test", "test", "test"),
                image_ids="my_keyframes.txt")  # fmt: skip
    try:
        assert pipeline.build_dataset(data, "test").image_ids == [(1, 2), (2, 0)]
    finally:
        (bop_root / "my_keyframes.txt").unlink()
    missing = (
        r"image_ids='nope\.txt': no such file, nor .*nope\.txt under data\.root.*=None to score"
    )
    with pytest.raises(pipeline.ConfigError, match=missing):
        pipeline.build_dataset({**data, "image_ids": "nope.txt"}, "test")


def test_the_real_keyframe_list_reads_as_bop_ycbv_pairs(shared_data):
    """PoseCNN's keyframe.txt: 2,949 frames of the test videos 48-59, frame numbers from 1."""
    real = shared_data / "ycbv_lists" / "posecnn_pytorch" / "data" / "YCB_Object" / "keyframe.txt"
    pairs = read_frame_list(real)
    assert len(pairs) == 2949 and (48, 1) in pairs and {s for s, _ in pairs} == set(range(48, 60))
    assert min(i for _, i in pairs) >= 1


def test_objects_without_a_visible_pixel_are_hidden_not_targets(broken, ds, tmp_path):
    """An annotated object with visib_fract 0 (bbox_visib -1) is no target (no box), but the record
    carries its pose as ``hidden`` for the YCB-Video protocol, which scores it; not with
    min_visib_fract > 0, nor in an image whose BOP targets file lists obj_ids."""
    first = ds[0]
    assert first["hidden"]["labels"].shape == (0,) and first["hidden"]["R"].shape == (0, 3, 3)

    def hide(d):
        d["0"][0].update(visib_fract=0.0, bbox_visib=[-1, -1, -1, -1], px_count_visib=0)

    _edit(_scene(broken, "gt_info"), hide)
    gt = json.loads(_scene(broken, "gt").read_text())["0"][0]
    record = BOPDataset(broken, "test", masks=False, class_names=ds.class_names)[0]
    np.testing.assert_array_equal(record["labels"], first["labels"][1:])
    np.testing.assert_array_equal(record["hidden"]["labels"], first["labels"][:1])
    np.testing.assert_allclose(record["hidden"]["R"][0], np.reshape(gt["cam_R_m2c"], (3, 3)))
    np.testing.assert_allclose(record["hidden"]["t"][0], np.asarray(gt["cam_t_m2c"]) / 1000.0)
    strict = BOPDataset(broken, "test", masks=False, min_visib_fract=0.1)[0]
    assert len(strict["hidden"]["labels"]) == 0
    targets = _write_targets(tmp_path / "t.json", [(1, 0, 2)])
    listed = BOPDataset(broken, "test", masks=False, image_ids=targets)[0]
    assert len(listed["hidden"]["labels"]) == 0
    frames = tmp_path / "keyframe.txt"
    frames.write_text("0001/000000\n")  # a frame list: every object of the image, hidden ones too
    assert len(BOPDataset(broken, "test", masks=False, image_ids=frames)[0]["hidden"]["t"]) == 1


def test_listed_targets_outside_the_classes_read_are_warned_about(broken, tmp_path, caplog):
    """A targets file's entries of obj_ids that data.obj_ids leaves out dropped out of scoring
    without a word (the scores then cover fewer targets than the file lists)."""
    targets = _write_targets(tmp_path / "t.json", [(1, 0, 1, 1), (1, 0, 2, 1), (1, 1, 1)])
    with caplog.at_level(logging.WARNING, logger="transpose_jax.data.bop"):
        ds = BOPDataset(broken, "test", masks=False, image_ids=targets, obj_ids=[2])
    assert "2 of its entries list obj_ids [1], outside the classes read" in caplog.text
    assert "config.data.obj_ids=[2]" in caplog.text
    assert ds.target_counts().sum() == 1
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="transpose_jax.data.bop"):
        BOPDataset(broken, "test", masks=False, image_ids=targets)
    assert "outside the classes read" not in caplog.text


@pytest.mark.parametrize("value", [10, -0.1])
def test_a_min_visib_fract_outside_zero_to_one_is_refused(bop_root, value):
    """min_visib_fract=10 (meant as 10 %) read every object as too occluded, the scored hidden
    ones too; bin/train refuses it in the config, the reader now does too."""
    hint = r"; 0\.1 for 10 %" if value == 10 else r"$"
    match = rf"min_visib_fract' is {value:g}, expected a fraction of the object's pixels in "
    with pytest.raises(DatasetError, match=match + rf"\[0, 1\]{hint}"):
        BOPDataset(bop_root, "test", min_visib_fract=value)


def test_min_visib_fract_keeps_an_object_at_the_threshold(bop_root):
    """bop_toolkit keeps ``visib_fract >= min_visib_fract``: the occluded object at exactly the
    threshold stays, just above it goes."""
    every = BOPDataset(bop_root, "test", masks=False)[0]
    fracs = every["visib_fract"]
    assert len(fracs) == 2 and fracs.min() < 1.0
    at = BOPDataset(bop_root, "test", masks=False, min_visib_fract=float(fracs.min()))[0]
    np.testing.assert_array_equal(at["labels"], every["labels"])
    above = float(np.nextafter(fracs.min(), 1.0))
    assert len(BOPDataset(bop_root, "test", masks=False, min_visib_fract=above)[0]["labels"]) == 1


def test_surface_samples_are_uniform_over_area():
    """Two triangles of areas 1/2 and 3/2 (m²): a quarter of the samples on the small one, and
    within a triangle the samples' mean is its centroid (the square-root barycentric map)."""
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [10, 0, 0], [13, 0, 0], [10, 1, 0]],
                        np.float32)  # fmt: skip
    faces = np.array([[0, 1, 2], [3, 4, 5]], np.int32)
    points = sample_surface((vertices, faces), 40_000, seed=0)
    small = points[:, 0] < 5
    assert abs(small.mean() - 0.25) < 0.01
    np.testing.assert_allclose(points[small].mean(0), [1 / 3, 1 / 3, 0], atol=0.01)
    np.testing.assert_allclose(points[~small].mean(0), [11, 1 / 3, 0], atol=0.02)


def test_diameter_is_the_largest_pairwise_distance():
    """diameter() over the convex hull equals the brute-force maximum over all pairs."""
    rng = np.random.default_rng(0)
    for _ in range(40):
        points = rng.normal(size=(40, 3)) * [0.05, 0.02, 0.01]
        brute = np.linalg.norm(points[:, None] - points[None], axis=-1).max()
        assert diameter(points) == pytest.approx(brute, rel=1e-12)


def test_visib_fract_and_bbox_visib_must_agree(broken):
    """visib_fract 0 beside a real box (a fraction rounded to 0), or a fraction beside BOP's
    [-1, -1, -1, -1], made a visible object a hidden one without a word."""
    info = json.loads(_scene(broken, "gt_info").read_text())
    for change, shown in (
        ({"visib_fract": 0.0}, r"= 0 and 'bbox_visib' = \[50\.0, 44\.0, "),
        ({"bbox_visib": [-1] * 4}, r"= 0\.\d+ and 'bbox_visib' = \[-1\.0, "),
    ):
        _edit(_scene(broken, "gt_info"), lambda d, c=change: d["0"][0].update(c))
        with pytest.raises(DatasetError, match=rf"image 0, gt 0 fields 'visib_fract' {shown}"):
            BOPDataset(broken, "test").target_counts()
        _scene(broken, "gt_info").write_text(json.dumps(info))
    _edit(_scene(broken, "gt_info"), lambda d: d["0"][0].update(visib_fract=0, bbox_visib=[-1] * 4))
    assert BOPDataset(broken, "test")[0]["hidden"]["labels"].tolist() == [0]  # a hidden one


def test_a_hidden_objects_translation_is_checked(broken):
    """Hidden objects are scored (the YCB-Video protocol), so their cam_t_m2c in metres is
    refused as a target's is; it was read as a pose 1 mm from the camera."""
    _edit(_scene(broken, "gt_info"), lambda d: d["0"][0].update(visib_fract=0, bbox_visib=[-1] * 4))
    _edit(_scene(broken, "gt"), lambda d: d["0"][0].update(
        cam_t_m2c=[v / 1000 for v in d["0"][0]["cam_t_m2c"]]))  # fmt: skip
    with pytest.raises(DatasetError, match=r"image 0, gt 0 field 'cam_t_m2c' = .* less than a "):
        BOPDataset(broken, "test")[0]


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("symmetries_discrete", "none", r"field 'symmetries_discrete' is 'none', expected a list"),
        ("symmetries_discrete", [[1, 0, 0]], r"'symmetries_discrete\[0\]' has shape \(3,\)"),
        ("symmetries_discrete", [list(np.diag([2, 1, 1, 1.0]).ravel())],
         r"'symmetries_discrete\[0\]' is not a rotation matrix"),
        ("symmetries_continuous", [{"axis": [0, 0, 1]}], r"continuous\[0\] missing field 'offset'"),
        ("symmetries_continuous", [{"axis": [0, 0, 0], "offset": [0, 0, 0]}], r"a zero vector"),
    ],
)  # fmt: skip
def test_malformed_symmetries_are_refused(broken, field, value, message):
    """A string or a malformed transform counted as a symmetry: the object trained and scored
    by ADD-S."""
    _edit(broken / "models" / "models_info.json", lambda d: d["2"].update({field: value}))
    with pytest.raises(DatasetError, match=rf"models_info\.json: obj_id 2 .*{message}"):
        assert BOPDataset(broken, "test").models is None  # raises first
    flip = list(np.diag([-1, -1, 1, 1.0]).ravel())  # a half turn about z: BOP's form
    _edit(broken / "models" / "models_info.json", lambda d: d["2"].update(
        symmetries_discrete=[flip], symmetries_continuous=[]))  # fmt: skip
    assert BOPDataset(broken, "test").models["symmetric"].tolist() == [True, True]


def test_repeated_json_keys_and_unlisted_images_are_named(broken, caplog):
    """An image id written twice in scene_gt.json kept only the second's objects; images in
    rgb/ that scene_camera.json does not list were left out silently."""
    text = _scene(broken, "gt").read_text()
    _scene(broken, "gt").write_text(text[:-1] + ', "0": []}')
    with pytest.raises(DatasetError, match=r"scene_gt\.json: key '0' appears twice in one object"):
        BOPDataset(broken, "test")
    _scene(broken, "gt").write_text(text)
    rgb = broken / "test" / "000001" / "rgb"
    shutil.copy(rgb / "000000.png", rgb / "000007.png")
    (rgb / "notes.txt").write_text("not an image")
    with caplog.at_level("WARNING", logger="transpose_jax.data.bop"):
        assert len(BOPDataset(broken, "test")) == 4
    assert "1 image files have no entry in their scene's scene_camera.json and are not read " \
        f"(first {rgb / '000007.png'})" in caplog.text  # fmt: skip


def test_a_principal_point_outside_the_image_is_refused(broken):
    """cam_K of another resolution read silently for images whose objects did not reach past
    the model's image; an image without objects too."""
    _edit(_scene(broken, "camera"), lambda d: d["1"].update(
        cam_K=(np.asarray(d["1"]["cam_K"]) * [1, 1, 10, 1, 1, 1, 1, 1, 1]).tolist()))  # fmt: skip
    match = r"scene_camera\.json: image 1 field 'cam_K' puts the principal point at \(cx, cy\) "
    with pytest.raises(DatasetError, match=match + r"= \(782, 60\.3\), outside the 160x120"):
        BOPDataset(broken, "test")[1]
