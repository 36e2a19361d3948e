"""Original-layout YCB-Video reader on the 15 real frames in ../shared/data/ycbv_carlocolizzi."""

from __future__ import annotations

import pathlib
import shutil

import cv2
import numpy as np
import pytest
import scipy.io
import trimesh

from transpose_jax.data.io import DatasetError
from transpose_jax.data.models import load_mesh, read_points
from transpose_jax.data.ycbv import SYMMETRIC_SETS, YCBVideo, read_frame_list, read_meta

# Published YCB-Video camera 1 (videos 0000-0059), PoseCNN / DenseFusion.
K_CAMERA1 = np.array([[1066.778, 0, 312.9869], [0, 1067.487, 241.3109], [0, 0, 1]])


@pytest.fixture(scope="module")
def paths(shared_data: pathlib.Path) -> dict[str, pathlib.Path]:
    return dict(
        root=shared_data / "ycbv_carlocolizzi",
        classes=shared_data / "ycbv_densefusion_config" / "dataset_config" / "classes.txt",
        keyframes=shared_data / "ycbv_lists" / "posecnn_pytorch" / "data" / "YCB_Object"
        / "keyframe.txt",
    )  # fmt: skip


@pytest.fixture(scope="module")
def ds(paths) -> YCBVideo:
    return YCBVideo(paths["root"], classes=paths["classes"])


@pytest.fixture(scope="module")
def records(ds) -> list[dict]:
    return [ds[i] for i in range(len(ds))]


def _project(points, R, t, K):
    cam = points @ R.T + t
    uvw = cam @ K.T
    return uvw[:, :2] / uvw[:, 2:], cam[:, 2]


def test_records_shapes_units_and_intrinsics(ds, records):
    assert len(ds) == 15 and ds.frames[0] == "0000/000001"
    assert len(ds.class_names) == 21 and ds.class_names[9] == "011_banana"
    for r in records:
        n = len(r["labels"])
        assert r["image"].shape == (480, 640, 3) and r["image"].dtype == np.uint8
        assert r["depth"].shape == (480, 640) and r["depth"].dtype == np.float32
        assert r["R"].shape == (n, 3, 3) and r["t"].shape == (n, 3)
        assert r["boxes"].shape == (n, 4) and r["masks"].shape == (n, 480, 640)
        assert r["visib_fract"].shape == (n,) and 3 <= n <= 6
        np.testing.assert_allclose(r["K"], K_CAMERA1, atol=1e-4)
        valid = r["depth"][r["depth"] > 0]
        assert 0.3 < np.median(valid) < 3.0  # metres (factor_depth 10000 applied)
        np.testing.assert_allclose(
            r["R"] @ np.swapaxes(r["R"], 1, 2), np.tile(np.eye(3), (n, 1, 1)), atol=1e-5
        )
        assert np.all((r["t"][:, 2] > 0.3) & (r["t"][:, 2] < 2.0))
        assert np.all((r["visib_fract"] > 0) & (r["visib_fract"] <= 1))


def test_models_fixed_size_and_symmetric_sets(ds, paths):
    m = ds.models
    # points.xyz has 2,620 points for 002_master_chef_can and 2,621 for the others.
    assert m["points"].shape == (21, 2620, 3) and m["points"].dtype == np.float32
    for c in (0, 9):
        assert len(np.unique(m["points"][c], axis=0)) == 2620  # a subset, no repeated point
    assert m["names"] == ds.class_names
    banana = m["diameter"][9]
    assert 0.18 < banana < 0.22  # YCB banana is ~0.196 m long
    names = np.array(m["names"])
    assert set(names[m["symmetric"]]) == set(SYMMETRIC_SETS["ycbv"]) and m["symmetric"].sum() == 5
    bop = YCBVideo(paths["root"], classes=paths["classes"], frames=["0049/000001"], symmetric="bop")
    assert set(names[bop.models["symmetric"]]) == set(SYMMETRIC_SETS["bop"])
    assert bop.models["symmetric"].sum() == 8
    with pytest.raises(ValueError, match="symmetric"):
        YCBVideo(paths["root"], classes=paths["classes"], symmetric="both")


def test_gt_pose_projects_into_label_mask(ds, records):
    """Fraction of projected points.xyz inside the object's label mask, per object."""
    fractions = {}
    for r in records:
        for k, c in enumerate(r["labels"]):
            uv, _ = _project(ds._points[c], r["R"][k], r["t"][k], r["K"])
            u, v = np.round(uv).astype(int).T
            inside = (u >= 0) & (u < 640) & (v >= 0) & (v < 480)
            hit = np.zeros(len(u), bool)
            hit[inside] = r["masks"][k][v[inside], u[inside]]
            fractions[f"{r['id']}:{ds.class_names[c]}"] = (hit.mean(), r["visib_fract"][k])
            # A pose shifted sideways by half the diameter must land far less inside the mask.
            shift = [0.5 * ds.models["diameter"][c], 0, 0]
            uv2, _ = _project(ds._points[c], r["R"][k], r["t"][k] + shift, r["K"])
            u2, v2 = np.round(uv2).astype(int).T
            ok2 = (u2 >= 0) & (u2 < 640) & (v2 >= 0) & (v2 < 480)
            hit2 = np.zeros(len(u2), bool)
            hit2[ok2] = r["masks"][k][v2[ok2], u2[ok2]]
            assert hit2.mean() < 0.6 * hit.mean()
    for key, (frac, visib) in sorted(fractions.items()):
        print(f"{key:40s} in-mask {frac:.3f}  visib_fract {visib:.3f}")
        assert frac > 0.25
        if visib > 0.95:  # unoccluded objects project almost entirely into their mask
            assert frac > 0.9, key
    assert np.median([f for f, _ in fractions.values()]) > 0.9


def test_depth_agrees_with_posed_model_surface(ds, records, paths):
    """The sensor depth matches the front surface of the posed model to a few mm."""
    for r in records:
        for k, c in enumerate(r["labels"]):
            uv, z = _project(ds._points[c], r["R"][k], r["t"][k], r["K"])
            u, v = np.round(uv).astype(int).T
            ok = (u >= 0) & (u < 640) & (v >= 0) & (v < 480)
            zbuf = np.full((480, 640), np.inf, np.float32)
            np.minimum.at(zbuf, (v[ok], u[ok]), z[ok])  # nearest model point per pixel
            # ~2.6k points leave gaps where only back-side points land: take the nearest point
            # within 3 pixels (a 7x7 minimum filter) as the front surface.
            zbuf = cv2.erode(zbuf, np.ones((7, 7), np.uint8))
            sel = np.isfinite(zbuf) & r["masks"][k] & (r["depth"] > 0)
            diff = r["depth"][sel] - zbuf[sel]
            assert abs(np.median(diff)) < 0.005, (r["id"], ds.class_names[c], np.median(diff))
    # Exact check with the real banana mesh: ray-cast every masked pixel.
    vertices, faces = load_mesh(paths["root"] / "models" / "011_banana" / "textured_simple.obj")
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    checked = 0
    for r in records:
        if 9 not in r["labels"]:
            continue
        k = list(r["labels"]).index(9)
        posed = mesh.copy()
        posed.vertices = vertices @ r["R"][k].T + r["t"][k]
        vs, us = np.nonzero(r["masks"][k] & (r["depth"] > 0))
        rays = np.stack([us, vs, np.ones_like(us)], -1) @ np.linalg.inv(r["K"]).T
        loc, ray_idx, _ = posed.ray.intersects_location(
            np.zeros_like(rays), rays, multiple_hits=False
        )
        rendered = loc[:, 2]
        measured = r["depth"][vs[ray_idx], us[ray_idx]]
        err = np.median(np.abs(measured - rendered))
        print(f"{r['id']} banana: {len(ray_idx)} pixels, median |depth - mesh| {1000 * err:.1f} mm")
        assert len(ray_idx) > 0.8 * len(us) and err < 0.005
        checked += 1
    assert checked == 6


def _mesh_visib_fract(vertices, faces, R, t, K, mask) -> float:
    """Visible pixels / the mesh silhouette united with them, the silhouette drawn (as BOP's
    calc_gt_info.py renders px_count_all) on a canvas three times the image's size."""
    h, w = mask.shape
    uv, _ = _project(vertices, R, t, K)
    canvas = np.zeros((3 * h, 3 * w), np.uint8)
    polygons = np.round((uv[faces] + [w, h]) * 16).astype(np.int32)
    cv2.fillPoly(canvas, list(polygons), 1, shift=4)
    full = canvas.astype(bool)
    full[h : 2 * h, w : 2 * w] |= mask
    return mask.sum() / full.sum()


def test_visib_fract_against_mesh_silhouette(ds, records, paths):
    """The point-splat silhouette behind visib_fract agrees with the real banana mesh's."""
    vertices, faces = load_mesh(paths["root"] / "models" / "011_banana" / "textured_simple.obj")
    for r in records:
        if 9 not in r["labels"]:
            continue
        k = list(r["labels"]).index(9)
        mesh_fract = _mesh_visib_fract(vertices, faces, r["R"][k], r["t"][k], r["K"], r["masks"][k])
        assert abs(r["visib_fract"][k] - mesh_fract) < 0.05, (r["id"], r["visib_fract"][k])


def test_visib_fract_counts_the_silhouette_beyond_the_image(tmp_path, paths, ds, records):
    """A truncated object is partly invisible (BOP's px_count_all counts beyond the border)."""
    # The sugar box of 0001/000001 leaves the image at the bottom (its points reach v = 501):
    # 0.994 with the silhouette clipped to the image, 0.932 with its off-image part.
    r = records[ds.frames.index("0001/000001")]
    sugar = list(r["labels"]).index(ds.class_names.index("004_sugar_box"))
    assert 0.92 < r["visib_fract"][sugar] < 0.95
    # Frame 0002/000001 (banana at x 148..319) cropped by 234 px on the left and padded back to
    # 640 px (cx - 234): the left border cuts the banana in half, its silhouette is unchanged.
    src = paths["root"] / "data" / "0002"
    (tmp_path / "data" / "0002").mkdir(parents=True)
    dx = 234
    for suffix in ("color.png", "depth.png", "label.png"):
        image = cv2.imread(str(src / f"000001-{suffix}"), cv2.IMREAD_UNCHANGED)
        shifted = np.zeros_like(image)
        shifted[:, :-dx] = image[:, dx:]
        cv2.imwrite(str(tmp_path / "data" / "0002" / f"000001-{suffix}"), shifted)
    meta = {k: v for k, v in scipy.io.loadmat(src / "000001-meta.mat").items() if k[:2] != "__"}
    meta["intrinsic_matrix"][0, 2] -= dx
    scipy.io.savemat(tmp_path / "data" / "0002" / "000001-meta.mat", meta)
    (tmp_path / "models").symlink_to(paths["root"] / "models")
    cut = YCBVideo(tmp_path, classes=paths["classes"])[0]
    whole = records[ds.frames.index("0002/000001")]
    k, k_cut = list(whole["labels"]).index(9), list(cut["labels"]).index(9)
    kept = cut["masks"][k_cut].sum() / whole["masks"][k].sum()
    assert 0.3 < kept < 0.7 and cut["boxes"][k_cut][0] == 0
    frac = cut["visib_fract"][k_cut]
    expected = whole["visib_fract"][k] * kept  # the full silhouette's area did not change
    vertices, faces = load_mesh(paths["root"] / "models" / "011_banana" / "textured_simple.obj")
    mesh = _mesh_visib_fract(vertices, faces, cut["R"][k_cut], cut["t"][k_cut], cut["K"],
                             cut["masks"][k_cut])  # fmt: skip
    print(f"cut banana: visib_fract {frac:.3f}, whole x kept {expected:.3f}, mesh {mesh:.3f}")
    assert abs(frac - expected) < 0.02 and abs(frac - mesh) < 0.05, (frac, expected, mesh)


def test_boxes_visible_and_full(paths, records):
    for r in records:
        for k in range(len(r["labels"])):
            ys, xs = np.nonzero(r["masks"][k])
            np.testing.assert_array_equal(r["boxes"][k], [xs.min(), ys.min(), xs.max(), ys.max()])
    full = YCBVideo(paths["root"], classes=paths["classes"], frames=["0049/000001"], box="full")
    rec = full[0]
    vis = records[9]
    assert vis["id"] == "0049/000001"
    # The amodal box contains the visible one (up to a couple of pixels of label-mask bleed).
    assert np.all(rec["boxes"][:, :2] <= vis["boxes"][:, :2] + 3)
    assert np.all(rec["boxes"][:, 2:] >= vis["boxes"][:, 2:] - 3)


def test_min_visib_fract_leaves_out_the_occluded(paths, records):
    fracs = np.concatenate([r["visib_fract"] for r in records])
    threshold = float(np.median(fracs))
    strict = YCBVideo(paths["root"], classes=paths["classes"], min_visib_fract=threshold)
    kept = [strict[i] for i in range(len(strict))]
    assert sum(len(r["labels"]) for r in kept) == int((fracs >= threshold).sum()) < len(fracs)
    assert strict.target_counts().sum() == sum(len(r["labels"]) for r in kept)
    for r, full in zip(kept, records, strict=True):
        np.testing.assert_array_equal(r["labels"], full["labels"][full["visib_fract"] >= threshold])


def test_target_counts_match_the_records(ds, records):
    labels = np.concatenate([r["labels"] for r in records])
    counts = ds.target_counts()
    np.testing.assert_array_equal(counts, np.bincount(labels, minlength=len(ds.class_names)))
    assert counts.sum() == 66 and (counts == 0).any()  # the sample shows some of the 21 classes


def test_keyframe_list(paths):
    frames = read_frame_list(paths["keyframes"])
    assert len(frames) == 2949 and frames[0] == "0048/000001"
    assert {"0049/000001", "0050/000001"} <= set(frames) and "0049/000002" not in frames
    assert {f[:4] for f in frames} == {f"{v:04d}" for v in range(48, 60)}
    with pytest.raises(DatasetError, match=r"2947 of 2949 listed frames.*0048/000001-meta\.mat"):
        YCBVideo(paths["root"], classes=paths["classes"], frames=paths["keyframes"])
    present = [f for f in frames if (paths["root"] / "data" / f"{f}-meta.mat").is_file()]
    ds = YCBVideo(paths["root"], classes=paths["classes"], frames=present)
    assert ds.frames == ["0049/000001", "0050/000001"]


# ---- bad input ----------------------------------------------------------------------------


@pytest.fixture
def broken(tmp_path, paths) -> pathlib.Path:
    """A one-frame copy of the sample (tmp_path only) that tests break in place."""
    return _copy_frame(tmp_path, paths, "0049")


def _copy_frame(tmp_path: pathlib.Path, paths: dict, video: str) -> pathlib.Path:
    """Frame 000001 of ``video`` and the models (linked) under ``tmp_path``."""
    src = paths["root"]
    (tmp_path / "data" / video).mkdir(parents=True)
    for suffix in ("color.png", "depth.png", "label.png", "meta.mat"):
        shutil.copy(src / "data" / video / f"000001-{suffix}", tmp_path / "data" / video)
    shutil.copy(paths["classes"], tmp_path / "classes.txt")
    for name in read_frame_list_classes(paths["classes"]):
        (tmp_path / "models" / name).mkdir(parents=True)
        (tmp_path / "models" / name / "points.xyz").symlink_to(src / "models" / name / "points.xyz")
    return tmp_path


def read_frame_list_classes(path: pathlib.Path) -> list[str]:
    return [line.strip() for line in path.read_text().splitlines() if line.strip()]


def _meta(root: pathlib.Path) -> pathlib.Path:
    return root / "data" / "0049" / "000001-meta.mat"


def test_broken_copy_reads_before_breaking(broken):
    assert len(YCBVideo(broken)[0]["labels"]) == 4  # classes.txt found in the root


def test_bad_color_image(broken):
    path = broken / "data" / "0049" / "000001-color.png"
    path.write_bytes(b"\x89PNG not really")
    with pytest.raises(DatasetError, match=r"000001-color\.png.*cannot decode the image"):
        YCBVideo(broken)[0]
    path.unlink()
    with pytest.raises(DatasetError, match=r"000001-color\.png: image file not found"):
        YCBVideo(broken)[0]


def test_bad_depth(broken):
    path = broken / "data" / "0049" / "000001-depth.png"
    cv2.imwrite(str(path), np.zeros((480, 640), np.uint8))
    with pytest.raises(DatasetError, match=r"000001-depth\.png: depth PNG dtype is uint8"):
        YCBVideo(broken)[0]
    cv2.imwrite(str(path), np.zeros((240, 320), np.uint16))
    with pytest.raises(DatasetError, match=r"000001-depth\.png: depth is 240x320.*480x640"):
        YCBVideo(broken)[0]


def test_bad_meta(broken):
    meta = scipy.io.loadmat(_meta(broken))
    good = {k: v for k, v in meta.items() if not k.startswith("__")}
    scipy.io.savemat(_meta(broken), {k: v for k, v in good.items() if k != "poses"})
    with pytest.raises(DatasetError, match=r"000001-meta\.mat: missing field 'poses'"):
        YCBVideo(broken)[0]
    scipy.io.savemat(_meta(broken), {**good, "intrinsic_matrix": np.eye(3, 4)})
    with pytest.raises(DatasetError, match=r"000001-meta\.mat: field 'intrinsic_matrix'.*\(3, 3\)"):
        YCBVideo(broken)[0]
    # MATLAB's IntrinsicMatrix is K transposed: [[fx, 0, 0], [s, fy, 0], [cx, cy, 1]].
    scipy.io.savemat(_meta(broken), {**good, "intrinsic_matrix": good["intrinsic_matrix"].T})
    with pytest.raises(DatasetError, match=r"000001-meta\.mat: field 'intrinsic_matrix' is not a "
                       r"valid camera matrix .*looks transposed"):  # fmt: skip
        YCBVideo(broken)[0]
    scipy.io.savemat(_meta(broken), {**good, "cls_indexes": np.array([[3], [6], [9], [40]])})
    with pytest.raises(DatasetError, match=r"field 'cls_indexes' entry 3 is 40"):
        YCBVideo(broken)[0]
    scipy.io.savemat(_meta(broken), {**good, "poses": good["poses"][:, :, :2]})
    with pytest.raises(DatasetError, match=r"field 'poses' has shape \(3, 4, 2\)"):
        YCBVideo(broken)[0]
    _meta(broken).write_bytes(b"MATLAB 5.0 MAT-file, truncated")
    with pytest.raises(DatasetError, match=r"000001-meta\.mat: malformed \.mat file"):
        read_meta(_meta(broken))


@pytest.mark.parametrize(
    "option, match",
    [
        (dict(min_visib_fract="high"), r"config\.data\.min_visib_fract: field 'min_visib_fract' is "
         r"'high', expected a finite number"),
        (dict(min_visib_fract=None), r"config\.data\.min_visib_fract: .*None, expected a finite"),
        (dict(symmetric="YCBV"), r"symmetric='YCBV' \(config\.data\.symmetric\): expected one of "
         r"\('ycbv', 'bop'\)"),
        (dict(box="amodal"), r"box='amodal' \(config\.data\.box\): expected one of"),
    ],
)  # fmt: skip
def test_bad_options_name_their_config_key(paths, option, match):
    """``float(min_visib_fract)`` failed with a bare "could not convert string to float" (or a
    TypeError for None); box and symmetric named no config key, unlike the BOP reader."""
    with pytest.raises(DatasetError, match=match):
        YCBVideo(paths["root"], classes=paths["classes"], frames=["0049/000001"], **option)


def test_bad_frame_list(tmp_path):
    path = tmp_path / "list.txt"
    path.write_text("0048/000001\n48/1\n")
    with pytest.raises(DatasetError, match=r"list\.txt: line 2 is '48/1'"):
        read_frame_list(path)


def test_text_files_saved_by_windows_editors_read(broken, tmp_path):
    """A classes.txt with a UTF-8 byte-order mark read its first name as '\ufeff002_master_chef_can'
    (then "point file not found" for a folder that exists); a UTF-16 frame list raised a bare
    UnicodeDecodeError naming no file. Both read now; bytes of no text encoding are one error
    naming the file."""
    reference = YCBVideo(broken, frames=["0049/000001"])[0]
    classes = broken / "classes.txt"
    classes.write_bytes(b"\xef\xbb\xbf" + classes.read_bytes())
    frames = tmp_path / "keyframe.txt"
    frames.write_text("0049/000001\n", encoding="utf-16")
    record = YCBVideo(broken, frames=str(frames))[0]
    np.testing.assert_array_equal(record["labels"], reference["labels"])
    frames.write_bytes(b"0049/00000\xb91\n")  # Latin-1, not UTF-8
    with pytest.raises(DatasetError, match=r"keyframe\.txt: the frame list is not UTF-8 text "
                                           r"\(byte 10 is 0xb9\); save it as UTF-8"):  # fmt: skip
        read_frame_list(frames)


def test_points_in_millimetres(broken, paths):
    path = broken / "models" / "011_banana" / "points.xyz"
    path.unlink()
    np.savetxt(path, 1000 * np.loadtxt(paths["root"] / "models" / "011_banana" / "points.xyz"))
    message = (
        r"011_banana/points\.xyz: the model points span 19\d(\.\d+)? m .*look like millimetres"
    )
    with pytest.raises(DatasetError, match=message):
        YCBVideo(broken)[0]
    with pytest.raises(DatasetError, match=message):
        _ = YCBVideo(broken).models


def test_pose_nearer_than_the_object(broken):
    """A pose that puts the camera inside the object (its points or t in another unit)."""
    meta = scipy.io.loadmat(_meta(broken))
    good = {k: v for k, v in meta.items() if not k.startswith("__")}
    poses = good["poses"].copy()
    poses[:, 3, 1] = [0.0, 0.0, 0.01]  # entry 1 is 007_tuna_fish_can (diameter 0.09 m)
    scipy.io.savemat(_meta(broken), {**good, "poses": poses})
    with pytest.raises(DatasetError, match=r"000001-meta\.mat: field 'poses' entry 1 puts the "
                       r"object 0\.01 m from the camera, less than a quarter .*007_tuna_fish_can/"
                       r"points\.xyz"):  # fmt: skip
        YCBVideo(broken)[0]


def test_target_count_reads_labels_and_cls_indexes_only(broken, caplog):
    frame = broken / "data" / "0049"
    (frame / "000001-color.png").unlink()  # not needed to count
    (frame / "000001-depth.png").unlink()
    assert YCBVideo(broken).target_counts().sum() == 4
    # An annotated object without a visible pixel is no target.
    label = cv2.imread(str(frame / "000001-label.png"), cv2.IMREAD_UNCHANGED)
    cls = scipy.io.loadmat(_meta(broken))["cls_indexes"].reshape(-1)
    label[label == cls[0]] = 0
    cv2.imwrite(str(frame / "000001-label.png"), label)
    with caplog.at_level("WARNING", logger="transpose_jax.data.ycbv"):
        assert YCBVideo(broken).target_counts().sum() == 3
    assert "1 objects that -meta.mat lists (cls_indexes) have no pixel" in caplog.text
    assert (
        YCBVideo(broken, min_visib_fract=0.5).target_counts().sum() == 2
    )  # 024_bowl is 0.44 visible
    cv2.imwrite(str(frame / "000001-label.png"), np.zeros_like(label))
    assert YCBVideo(broken).target_counts().sum() == 0
    meta = scipy.io.loadmat(_meta(broken))
    good = {k: v for k, v in meta.items() if not k.startswith("__")}
    scipy.io.savemat(_meta(broken), {**good, "cls_indexes": np.array([[3], [6], [9], [40]])})
    with pytest.raises(DatasetError, match=r"000001-meta\.mat: field 'cls_indexes' entry 3 is 40"):
        YCBVideo(broken).target_counts().sum()


def _write_meta(path: pathlib.Path, **fields) -> pathlib.Path:
    """A synthetic two-object -meta.mat (identity rotations, 1 m ahead), ``fields`` replaced."""
    poses = np.zeros((3, 4, 2))
    poses[:, :3] = np.eye(3)[..., None]
    poses[2, 3] = 1.0
    meta = dict(poses=poses, cls_indexes=np.array([[1.0], [2.0]]), intrinsic_matrix=K_CAMERA1,
                factor_depth=np.array([[10000.0]]))  # fmt: skip
    scipy.io.savemat(path, {**meta, **fields})
    return path


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_non_finite_pose_is_refused(tmp_path, value):
    """A NaN pose passed the shape check and became NaN boxes with visib_fract 1.0."""
    path = _write_meta(tmp_path / "000001-meta.mat")
    np.testing.assert_array_equal(read_meta(path)["cls_indexes"], [1, 2])
    assert read_meta(path)["poses"].shape == (2, 3, 4)
    poses = scipy.io.loadmat(path)["poses"]
    poses[0, 3, 1] = value
    _write_meta(path, poses=poses)
    with pytest.raises(DatasetError, match=r"000001-meta\.mat: entry 1 field 'poses' has "
                       r"non-finite values"):  # fmt: skip
        read_meta(path)


@pytest.mark.parametrize(
    "R, match",
    [
        (2 * np.eye(3), r"not a rotation matrix: max \|R Rᵀ - I\| = 3"),
        (np.diag([1.0, 1.0, -1.0]), r"not a rotation matrix \(a reflection: det -1\)"),
    ],
)
def test_non_rotation_pose_is_refused(tmp_path, R, match):
    path = _write_meta(tmp_path / "000001-meta.mat")
    poses = scipy.io.loadmat(path)["poses"]
    poses[:, :3, 1] = R
    _write_meta(path, poses=poses)
    with pytest.raises(DatasetError, match=r"000001-meta\.mat: entry 1 field 'poses' is " + match
                       + r".*R = poses\[:, :3, 1\]"):  # fmt: skip
        read_meta(path)


@pytest.mark.parametrize("value, shown", [(2.5, "2.5"), (np.nan, "nan")])
def test_non_integer_cls_indexes_are_refused(tmp_path, value, shown):
    """``.astype(np.int64)`` truncated 2.5 to class 2 without a word."""
    path = _write_meta(tmp_path / "000001-meta.mat", cls_indexes=np.array([[1.0], [value]]))
    with pytest.raises(DatasetError, match=rf"000001-meta\.mat: entry 1 field 'cls_indexes' is "
                       rf"{shown}, expected an integer"):  # fmt: skip
        read_meta(path)


def test_non_finite_model_points_are_refused(tmp_path):
    """np.loadtxt reads "nan": the diameter became NaN and cKDTree failed naming no file."""
    path = tmp_path / "points.xyz"
    path.write_text("0.0 0.0 0.0\n0.1 nan 0.0\n0.0 0.1 inf\n")
    with pytest.raises(DatasetError, match=r"points\.xyz: 2 of 3 points have non-finite "
                       r"coordinates, first row 1 \(0-based\) = \[0\.1, nan, 0\.0\]"):  # fmt: skip
        read_points(path)


def test_non_finite_points_xyz_names_the_file(broken):
    path = broken / "models" / "011_banana" / "points.xyz"
    points = np.loadtxt(path)
    path.unlink()
    points[5, 2] = np.nan
    np.savetxt(path, points)
    with pytest.raises(DatasetError, match=r"011_banana/points\.xyz: 1 of \d+ points have "
                       r"non-finite coordinates, first row 5"):  # fmt: skip
        _ = YCBVideo(broken).models


def test_non_numeric_pose_is_refused(tmp_path):
    """A text ``poses`` field (a MATLAB char array) failed inside numpy with a bare ValueError."""
    path = _write_meta(tmp_path / "000001-meta.mat", poses="identity")
    with pytest.raises(DatasetError, match=r"000001-meta\.mat: field 'poses' is not numeric"):
        read_meta(path)


def test_a_frame_listed_twice_is_refused(broken):
    """It would be scored twice in every table."""
    with pytest.raises(DatasetError, match=r"frames: frame 0049/000001 is listed twice"):
        YCBVideo(broken, frames=["0049/000001", "0049/000001"])
    (broken / "twice.txt").write_text("0049/000001\n0049/000001\n")
    with pytest.raises(DatasetError, match=r"twice\.txt: frame 0049/000001 is listed twice"):
        YCBVideo(broken, frames=broken / "twice.txt")


def test_a_listed_object_without_label_pixels_is_hidden_with_its_pose(broken):
    """-meta.mat lists an object -label.png shows no pixel of: no target (no box), but the record
    carries it as ``hidden`` (class and pose), which bin/evaluate scores as the toolbox does."""
    frame = broken / "data" / "0049"
    before = YCBVideo(broken)[0]
    assert len(before["hidden"]["labels"]) == 0
    label = cv2.imread(str(frame / "000001-label.png"), cv2.IMREAD_UNCHANGED)
    meta = scipy.io.loadmat(_meta(broken))
    cls = meta["cls_indexes"].reshape(-1)
    label[label == cls[1]] = 0
    cv2.imwrite(str(frame / "000001-label.png"), label)
    after = YCBVideo(broken)[0]
    np.testing.assert_array_equal(after["labels"], np.delete(before["labels"], 1))
    np.testing.assert_array_equal(after["hidden"]["labels"], [cls[1] - 1])
    np.testing.assert_allclose(after["hidden"]["R"][0], before["R"][1])
    np.testing.assert_allclose(after["hidden"]["t"][0], before["t"][1])
    assert len(YCBVideo(broken, min_visib_fract=0.01)[0]["hidden"]["labels"]) == 0


def test_depth_is_divided_by_the_frames_own_factor_depth(broken):
    """Every sample's -meta.mat has factor_depth 10000: a frame with 5000 must read its depth
    PNG through its own value, not a constant."""
    raw = cv2.imread(str(broken / "data" / "0049" / "000001-depth.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(YCBVideo(broken)[0]["depth"], raw / 10000.0, rtol=1e-6)
    mat = {k: v for k, v in scipy.io.loadmat(_meta(broken)).items() if k[:2] != "__"}
    scipy.io.savemat(_meta(broken), {**mat, "factor_depth": np.array([[5000.0]])})
    np.testing.assert_allclose(YCBVideo(broken)[0]["depth"], raw / 5000.0, rtol=1e-6)


def _save_meta(root: pathlib.Path, **changes) -> None:
    mat = {k: v for k, v in scipy.io.loadmat(_meta(root)).items() if k[:2] != "__"}
    scipy.io.savemat(_meta(root), {**mat, **changes})


@pytest.mark.parametrize(
    "scale, shown",
    [(1000.0, r"the model spans x 3\d\d\.\d\.\.3\d\d\.\d"), (-1.0, "the model reaches behind")],
)
def test_a_pose_whose_model_misses_its_label_pixels_is_refused(broken, scale, shown):
    """Translations in millimetres (the object read 1000 times too far, 3 px wide) or of the
    wrong sign were read as poses; every visib_fract then came out 1.0."""
    poses = scipy.io.loadmat(_meta(broken))["poses"].copy()
    poses[:, 3, :] *= scale
    _save_meta(broken, poses=poses)
    match = r"000001-label\.png: the pixels of class 3 \(004_sugar_box\) span .*'poses' entry 0"
    with pytest.raises(DatasetError, match=rf"{match}.*{shown}.*poses are in metres"):
        YCBVideo(broken)[0]


def test_a_classes_txt_in_another_order_is_refused(broken):
    """Two lines of classes.txt swapped posed the mug's model on the sugar box's pixels."""
    names = read_frame_list_classes(broken / "classes.txt")
    names[2], names[5] = names[5], names[2]
    (broken / "classes.txt").write_text("\n".join(names) + "\n")
    with pytest.raises(DatasetError, match=r"the pixels of class 3 \(007_tuna_fish_can\) .*"
                       r"classes\.txt is not in the dataset's order"):  # fmt: skip
        YCBVideo(broken)[0]
    (broken / "classes.txt").write_text("\n".join([*names[:3], "", *names[3:]]) + "\n\n")
    with pytest.raises(DatasetError, match=r"classes\.txt: line 4 is blank: line i names class"):
        YCBVideo(broken)
    (broken / "classes.txt").write_text("\n".join(names[:3] + names[2:]) + "\n")
    with pytest.raises(DatasetError, match=r"class name 007_tuna_fish_can is listed twice"):
        YCBVideo(broken)


def test_a_wrong_factor_depth_is_refused(broken):
    """factor_depth 1000 for 10000 read every depth 10 times too far, silently."""
    _save_meta(broken, factor_depth=np.array([[1000.0]]))
    match = r"000001-meta\.mat: field 'factor_depth' = 1000 disagrees with the poses: .* 9\.\d+, "
    with pytest.raises(DatasetError, match=match + r".*about [19]\.?\d*e\+0[34] would agree"):
        YCBVideo(broken)[0]


def test_label_objects_without_a_pose_and_repeated_classes_are_refused(broken):
    """Label pixels of a class cls_indexes does not list were dropped without a word (every
    object of a 0-based list among them); a class listed twice became two targets of one mask."""
    label_path = broken / "data" / "0049" / "000001-label.png"
    label = cv2.imread(str(label_path), cv2.IMREAD_UNCHANGED)
    painted = label.copy()
    painted[:20, :20] = 5  # 005_tomato_soup_can, not in this frame's cls_indexes [3, 6, 9, 13]
    cv2.imwrite(str(label_path), painted)
    match = r"000001-label\.png: shows class values \[5\], which .* \[3, 6, 9, 13\] does not list"
    for read in (lambda ds: ds[0], lambda ds: ds.target_counts()):
        with pytest.raises(DatasetError, match=match):
            read(YCBVideo(broken))
    cv2.imwrite(str(label_path), label)
    _save_meta(broken, cls_indexes=np.array([[3], [6], [6], [13]]))
    with pytest.raises(DatasetError, match=r"'cls_indexes' lists class 6 twice \(entries 1 and 2"):
        YCBVideo(broken).target_counts()
    _save_meta(broken, cls_indexes=np.array([[3], [6], [9], [13]]))
    label_path.write_bytes(cv2.imencode(".jpg", label)[1].tobytes())
    with pytest.raises(DatasetError, match=r"000001-label\.png: the label is a JPEG"):
        YCBVideo(broken)[0]


def test_a_camera_matrix_of_another_resolution_is_refused(broken):
    K = scipy.io.loadmat(_meta(broken))["intrinsic_matrix"].copy()
    K[0, 2] *= 10
    _save_meta(broken, intrinsic_matrix=K)
    with pytest.raises(DatasetError, match=r"'intrinsic_matrix' puts the principal point at "
                       r"\(cx, cy\) = \(3129\.87, 241\.311\), outside the 640x480"):  # fmt: skip
        YCBVideo(broken)[0]


def test_too_few_model_points_are_refused(broken, paths):
    """A 10-point points.xyz shrank every class to 10 points and its diameter by a quarter; a
    1-point one crashed in an OverflowError naming no file."""
    path = broken / "models" / "009_gelatin_box" / "points.xyz"
    points = read_points(path)
    path.unlink()
    np.savetxt(path, points[:10])
    with pytest.raises(DatasetError, match=r"009_gelatin_box/points\.xyz: 10 model points, fewer "):
        assert YCBVideo(broken).models is None  # raises first


def test_default_frames_leave_out_odd_names(broken, caplog):
    """A copied video folder ('0049 copy', as in the sample's source) and macOS ._ files were
    read as frames: the video trained twice, and ._0000 failed on files that never existed."""
    shutil.copytree(broken / "data" / "0049", broken / "data" / "0049 copy")
    (broken / "data" / "0049" / "._000001-meta.mat").write_bytes(b"\0")
    with caplog.at_level("WARNING", logger="transpose_jax.data.ycbv"):
        assert YCBVideo(broken).frames == ["0049/000001"]
    assert "2 -meta.mat files are not named VVVV/FFFFFF-meta.mat and are left out" in caplog.text


def test_a_transposed_rotation_is_refused(tmp_path, paths):
    """The cracker box's rotation written transposed (frame 0001/000001) keeps its image's
    extent around its label pixels, so the box check passed it, but a quarter of those pixels
    fall outside the image of the model so turned: one error naming the label, the meta file
    and the entry."""
    root = _copy_frame(tmp_path, paths, "0001")
    meta_path = root / "data" / "0001" / "000001-meta.mat"
    meta = scipy.io.loadmat(meta_path)
    good = {k: v for k, v in meta.items() if not k.startswith("__")}
    assert good["cls_indexes"].ravel()[1] == 2  # entry 1 is 003_cracker_box
    poses = good["poses"].copy()
    poses[:, :3, 1] = poses[:, :3, 1].T
    scipy.io.savemat(meta_path, {**good, "poses": poses})
    with pytest.raises(DatasetError, match=r"0001/000001-label\.png: 2\d% of the pixels of "
                       r"class 2 \(003_cracker_box\) lie over \d+ px outside its model's image "
                       r"at its pose \(.*000001-meta\.mat field 'poses' entry 1.*the rotation "
                       r"written transposed"):  # fmt: skip
        YCBVideo(root)[0]
