"""KITTI depth reader: real object-benchmark frames (Velodyne + calib) and hand-made raw layouts."""

from __future__ import annotations

import logging
import pathlib
import shutil

import cv2
import numpy as np
import pytest

# Published P2 intrinsics of these object-benchmark frames (their calib files, KITTI devkit).
from transpose_jax.data.io import DatasetError
from transpose_jax.data.kitti import (
    KITTIDepth,
    MissingSplitList,
    read_calib,
    read_scan,
    read_split,
    velodyne_to_depth,
)

FX_CX_CY = {
    "000000": (707.0493, 604.0814, 180.5066),
    "000001": (721.5377, 609.5593, 172.854),
    "000002": (721.5377, 609.5593, 172.854),
}
DRIVE = "2011_09_26_drive_0002_sync"
FRAME = "0000000069"


@pytest.fixture(scope="module")
def obj_root(shared_data: pathlib.Path) -> pathlib.Path:
    return shared_data / "kitti_object_kuixu" / "data" / "object" / "training"


@pytest.fixture(scope="module")
def obj_ds(obj_root) -> KITTIDepth:
    return KITTIDepth(obj_root)


@pytest.fixture(scope="module")
def obj_records(obj_ds) -> list[dict]:
    return [obj_ds[i] for i in range(len(obj_ds))]


def test_object_layout_records(obj_ds, obj_records):
    assert obj_ds.layout == "object" and obj_ds.source == "velodyne" and len(obj_ds) == 3
    assert obj_ds.class_names == [] and obj_ds.models["points"].shape[0] == 0
    for r in obj_records:
        h, w = r["image"].shape[:2]
        assert (h, w) == ((370, 1224) if r["id"] == "000000" else (375, 1242))
        fx, cx, cy = FX_CX_CY[r["id"]]
        np.testing.assert_allclose(r["K"], [[fx, 0, cx], [0, fx, cy], [0, 0, 1]], atol=1e-4)
        assert r["depth"].shape == (h, w) and r["depth"].dtype == np.float32
        assert r["labels"].shape == (0,) and r["R"].shape == (0, 3, 3) and r["t"].shape == (0, 3)
        assert r["boxes"].shape == (0, 4) and r["masks"].shape == (0, h, w)
        assert r["visib_fract"].shape == (0,)


def test_velodyne_projection_inside_image_and_in_range(obj_root, obj_records):
    for r in obj_records:
        depth = r["depth"]
        rows, _ = np.nonzero(depth)
        z = depth[depth > 0]
        print(
            f"{r['id']}: {z.size} depth pixels, {z.min():.2f}..{z.max():.2f} m, rows {rows.min()}+"
        )
        assert z.size > 15000  # a 64-beam scan leaves ~20k returns in the front camera
        assert 2.0 < z.min() and z.max() < 120.0  # KITTI's Velodyne range
        # The HDL-64E looks at most ~2 deg up: nothing lands in the top quarter of the image.
        assert rows.min() > 0.25 * depth.shape[0]
        scan = read_scan(obj_root / "velodyne" / f"{r['id']}.bin")
        assert z.size < len(scan) / 3  # most of the 360-degree scan is outside the camera


def _box_points(scan, calib, label):
    """Velodyne points inside a label's 3D box (rectified camera frame of image_2)."""
    Tr = calib["Tr_velo_to_cam"].reshape(3, 4)
    cam = (scan[:, :3] @ Tr[:, :3].T + Tr[:, 3]) @ calib["R0_rect"].reshape(3, 3).T
    h, w, l, x, y, z, ry = label
    c, s = np.cos(ry), np.sin(ry)
    Ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    obj = (cam - [x, y, z]) @ Ry  # R_y^T (p - loc), as row vectors
    inside = (np.abs(obj[:, 0]) <= l / 2) & (obj[:, 1] <= 0) & (obj[:, 1] >= -h)
    return inside & (np.abs(obj[:, 2]) <= w / 2)


def test_projection_agrees_with_3d_labels(obj_root, obj_records):
    """Points in each labelled 3D box project into its 2D box at its distance (P2·R0·Tr)."""
    checked = 0
    for r in obj_records:
        calib = read_calib(obj_root / "calib" / f"{r['id']}.txt")
        scan = read_scan(obj_root / "velodyne" / f"{r['id']}.bin")
        P, R0 = calib["P2"].reshape(3, 4), calib["R0_rect"].reshape(3, 3)
        Tr = calib["Tr_velo_to_cam"].reshape(3, 4)
        for line in (obj_root / "label_2" / f"{r['id']}.txt").read_text().splitlines():
            f = line.split()
            if f[0] == "DontCare":
                continue
            x1, y1, x2, y2 = map(float, f[4:8])
            h, w, l, x, y, z, ry = map(float, f[8:15])
            inside = _box_points(scan, calib, (h, w, l, x, y, z, ry))
            if inside.sum() < 10:
                continue  # far objects get too few returns
            d = velodyne_to_depth(scan[inside], P, R0, Tr, r["depth"].shape)
            vs, us = np.nonzero(d)
            in_box = (us >= x1 - 3) & (us <= x2 + 3) & (vs >= y1 - 3) & (vs <= y2 + 3)
            frac = in_box.mean()
            print(f"{r['id']} {f[0]:10s} z={z:5.1f} m: {inside.sum()} points, {frac:.3f} in 2D box")
            assert frac > 0.95
            assert np.all(np.abs(d[d > 0] - z) < max(l, w))
            # The full-scan depth map holds these points (or nearer ones in front of them).
            assert np.all(r["depth"][vs, us] <= d[vs, us] + 1e-5)
            checked += 1
    assert checked >= 5


# ---- raw layout (hand-made from the real frame 000001) -----------------------------------------


def _fmt(name: str, values) -> str:
    return f"{name}: " + " ".join(f"{v:.12e}" for v in np.ravel(values))


@pytest.fixture
def raw_root(tmp_path, obj_root) -> pathlib.Path:
    """A raw + depth-benchmark layout for one frame, built from object frame 000001."""
    calib = read_calib(obj_root / "calib" / "000001.txt")
    date = tmp_path / "2011_09_26"
    (date / DRIVE / "image_02" / "data").mkdir(parents=True)
    (date / DRIVE / "velodyne_points" / "data").mkdir(parents=True)
    shutil.copy(
        obj_root / "image_2" / "000001.png", date / DRIVE / "image_02" / "data" / f"{FRAME}.png"
    )
    shutil.copy(
        obj_root / "velodyne" / "000001.bin",
        date / DRIVE / "velodyne_points" / "data" / f"{FRAME}.bin",
    )
    (date / "calib_cam_to_cam.txt").write_text("\n".join([
        "calib_time: 09-Jan-2012 13:57:47", _fmt("P_rect_02", calib["P2"]),
        _fmt("P_rect_03", calib["P3"]), _fmt("R_rect_00", calib["R0_rect"]),
    ]) + "\n")  # fmt: skip
    Tr = calib["Tr_velo_to_cam"].reshape(3, 4)
    (date / "calib_velo_to_cam.txt").write_text("\n".join([
        "calib_time: 15-Mar-2012 11:37:16", _fmt("R", Tr[:, :3]), _fmt("T", Tr[:, 3]),
    ]) + "\n")  # fmt: skip
    depth = KITTIDepth(obj_root, files=["000001"])[0]["depth"]
    gt = (
        tmp_path
        / "data_depth_annotated"
        / "train"
        / DRIVE
        / "proj_depth"
        / "groundtruth"
        / "image_02"
    )
    gt.mkdir(parents=True)
    cv2.imwrite(str(gt / f"{FRAME}.png"), np.round(depth * 256).astype(np.uint16))
    image = f"2011_09_26/{DRIVE}/image_02/data/{FRAME}.png"
    (tmp_path / "eigen_test_files_with_gt.txt").write_text(
        f"{image} {DRIVE}/proj_depth/groundtruth/image_02/{FRAME}.png 721.5377\n"
        f"2011_09_26/{DRIVE}/image_02/data/0000000070.png None 721.5377\n"
    )
    (tmp_path / "test_files.txt").write_text(f"2011_09_26/{DRIVE} 69 l\n")
    return tmp_path


def test_raw_layout_png_and_velodyne(raw_root, obj_ds, caplog):
    reference = obj_ds[1]
    with caplog.at_level(logging.WARNING, logger="transpose_jax.data.kitti"):
        png = KITTIDepth(raw_root, files=raw_root / "eigen_test_files_with_gt.txt")
    assert "1 of 2 entries have no depth PNG" in caplog.text and len(png) == 1
    r = png[0]
    assert png.layout == "raw" and r["id"] == f"{DRIVE}/image_02/{FRAME}"
    np.testing.assert_allclose(r["K"], reference["K"])
    valid = reference["depth"] > 0
    np.testing.assert_array_equal(r["depth"] > 0, valid)
    np.testing.assert_allclose(
        r["depth"][valid], reference["depth"][valid], atol=1 / 512
    )  # uint16/256
    mono = KITTIDepth(raw_root, files=raw_root / "test_files.txt")
    np.testing.assert_array_equal(mono[0]["depth"], r["depth"])
    # Image paths alone (a list, or a list file of one column): the benchmark's depth beside them.
    (raw_root / "images.txt").write_text(f"2011_09_26/{DRIVE}/image_02/data/{FRAME}.png\n")
    for files in ([f"2011_09_26/{DRIVE}/image_02/data/{FRAME}.png"], raw_root / "images.txt"):
        np.testing.assert_array_equal(KITTIDepth(raw_root, files=files)[0]["depth"], r["depth"])
    velo = KITTIDepth(raw_root, files=raw_root / "test_files.txt", source="velodyne")
    np.testing.assert_array_equal(
        velo[0]["depth"], reference["depth"]
    )  # same chain, raw calib files


def test_read_split_formats(raw_root):
    assert read_split(raw_root / "test_files.txt") == [(
        f"2011_09_26/{DRIVE}/image_02/data/{FRAME}.png",
        f"{DRIVE}/proj_depth/groundtruth/image_02/{FRAME}.png",
    )]  # fmt: skip
    assert read_split(raw_root / "eigen_test_files_with_gt.txt")[1][1] is None
    bad = raw_root / "bad.txt"
    bad.write_text("2011_09_26/x 69\n")
    with pytest.raises(DatasetError, match=r"bad\.txt: line 1"):
        read_split(bad)


def _gt_png(root: pathlib.Path) -> pathlib.Path:
    return (
        root
        / "data_depth_annotated"
        / "train"
        / DRIVE
        / "proj_depth"
        / "groundtruth"
        / "image_02"
        / f"{FRAME}.png"
    )


def test_bad_depth_png(raw_root):
    split = raw_root / "test_files.txt"
    cv2.imwrite(str(_gt_png(raw_root)), np.zeros((375, 1242), np.uint8))
    with pytest.raises(DatasetError, match=rf"{FRAME}\.png: depth PNG dtype is uint8"):
        KITTIDepth(raw_root, files=split)[0]
    cv2.imwrite(str(_gt_png(raw_root)), np.zeros((370, 1224), np.uint16))
    with pytest.raises(DatasetError, match=r"depth is 370x1224 \(HxW\), expected 375x1242"):
        KITTIDepth(raw_root, files=split)[0]
    _gt_png(raw_root).unlink()
    with pytest.raises(DatasetError, match=rf"1 listed depth PNGs not found.*{FRAME}\.png"):
        KITTIDepth(raw_root, files=split)


def test_depth_benchmark_unpacked_in_root(raw_root):
    """data_depth_annotated.zip holds train/ and val/: unpacked in root itself (the layout
    configs/kitti_depth.py documents) or in root/data_depth_annotated, both are found."""
    split = raw_root / "test_files.txt"
    reference = KITTIDepth(raw_root, files=split)[0]["depth"]
    (raw_root / "val").mkdir()
    shutil.move(raw_root / "data_depth_annotated" / "train" / DRIVE, raw_root / "val" / DRIVE)
    np.testing.assert_array_equal(KITTIDepth(raw_root, files=split)[0]["depth"], reference)
    shutil.rmtree(raw_root / "val")
    with pytest.raises(DatasetError, match=r"not found under .*data_depth_annotated or .*"):
        KITTIDepth(raw_root, files=split)
    with pytest.raises(DatasetError, match=r"files='all' reads every frame of the object layout"):
        KITTIDepth(raw_root, files="all")


def test_bad_calib_scan_and_image(raw_root):
    split = raw_root / "test_files.txt"
    cam = raw_root / "2011_09_26" / "calib_cam_to_cam.txt"
    text = cam.read_text()
    lines = [
        ln if not ln.startswith("P_rect_02") else " ".join(ln.split()[:-1])
        for ln in text.splitlines()
    ]
    cam.write_text("\n".join(lines))
    with pytest.raises(
        DatasetError, match=r"calib_cam_to_cam\.txt: field 'P_rect_02' has shape \(11,\)"
    ):
        KITTIDepth(raw_root, files=split)[0]
    cam.write_text(text.replace("P_rect_02", "P_rect_XX"))
    with pytest.raises(DatasetError, match=r"calib_cam_to_cam\.txt: missing field 'P_rect_02'"):
        KITTIDepth(raw_root, files=split)[0]
    # A damaged value (a stray comma) is named as such, not as a missing field.
    damaged = [ln.replace("e+02 ", "e+02, ", 1) if ln.startswith("P_rect_02") else ln
               for ln in text.splitlines()]  # fmt: skip
    cam.write_text("\n".join(damaged))
    with pytest.raises(
        DatasetError, match=r"calib_cam_to_cam\.txt: field 'P_rect_02' is not numeric"
    ):
        KITTIDepth(raw_root, files=split)[0]
    cam.write_text(text)
    scan = raw_root / "2011_09_26" / DRIVE / "velodyne_points" / "data" / f"{FRAME}.bin"
    points = scan.read_bytes()
    # Cut inside a float (np.fromfile would drop it silently), inside a point, or to nothing.
    for cut in (points[:-1], points[:-4], points[: len(points) // 2 + 3], b""):
        scan.write_bytes(cut)
        with pytest.raises(
            DatasetError,
            match=rf"\.bin: Velodyne scan is {len(cut)} bytes, not a non-zero multiple of 16",
        ):
            KITTIDepth(raw_root, files=split, source="velodyne")[0]
    # float64 written where float32 is meant: the same bytes read as absurd coordinates.
    scan.write_bytes(np.frombuffer(points, np.float32).astype(np.float64).tobytes())
    with pytest.raises(DatasetError, match=r"\.bin: \d+ of \d+ points are not finite or lie"):
        KITTIDepth(raw_root, files=split, source="velodyne")[0]
    scan.write_bytes(points)
    assert (KITTIDepth(raw_root, files=split, source="velodyne")[0]["depth"] > 0).sum() > 100
    image = raw_root / "2011_09_26" / DRIVE / "image_02" / "data" / f"{FRAME}.png"
    image.write_bytes(image.read_bytes()[:200])
    with pytest.raises(DatasetError, match=rf"{FRAME}\.png: cannot decode the image"):
        KITTIDepth(raw_root, files=split)[0]
    with pytest.raises(DatasetError, match=r"nowhere: KITTI folder not found"):
        KITTIDepth(raw_root / "nowhere", files=split)


def test_calibrations_that_are_no_camera_are_refused(raw_root):
    """P_rect_02 written transposed, a principal point of another resolution, R_rect_00 and the
    Velodyne rotation in mm: each read silently before (a garbage K, depths 1000 times too
    far), each one error naming the file and field now."""
    split = raw_root / "test_files.txt"
    cam = raw_root / "2011_09_26" / "calib_cam_to_cam.txt"
    velo = raw_root / "2011_09_26" / "calib_velo_to_cam.txt"
    cam_text, velo_text = cam.read_text(), velo.read_text()
    calib = read_calib(cam)
    P, R = calib["P_rect_02"].reshape(3, 4), calib["R_rect_00"].reshape(3, 3)
    transposed = np.concatenate([P[:, :3].T, P[:, 3:]], 1)
    wide = P * [[3.0], [3.0], [1.0]]  # a calibration of three times the image size
    for P_bad, match in [
        (transposed, r"field 'P_rect_02' is not a valid camera matrix \(the last column is"),
        (wide, r"field 'P_rect_02' puts the principal point at \(cx, cy\) = \(1828\.68, "
               r"5\d\d\.\d+\), outside the 1242x375"),
    ]:  # fmt: skip
        cam.write_text(cam_text.replace(_fmt("P_rect_02", P), _fmt("P_rect_02", P_bad)))
        with pytest.raises(DatasetError, match=r"calib_cam_to_cam\.txt:.*" + match):
            KITTIDepth(raw_root, files=split)[0]
    cam.write_text(cam_text.replace(_fmt("R_rect_00", R), _fmt("R_rect_00", R * 1000)))
    with pytest.raises(DatasetError, match=r"calib_cam_to_cam\.txt: calibration field "
                                           r"'R_rect_00' is not a rotation matrix"):  # fmt: skip
        KITTIDepth(raw_root, files=split)[0]
    cam.write_text(cam_text)
    R_velo = read_calib(velo)["R"].reshape(3, 3)
    velo.write_text(velo_text.replace(_fmt("R", R_velo), _fmt("R", R_velo * 1000)))
    assert (KITTIDepth(raw_root, files=split)[0]["depth"] > 0).any()  # PNG depth: not read
    with pytest.raises(DatasetError, match=r"calib_velo_to_cam\.txt: calibration field 'R' is "
                                           r"not a rotation matrix"):  # fmt: skip
        KITTIDepth(raw_root, files=split, source="velodyne")[0]


def test_monodepth2s_jpeg_copy_of_the_raw_data_reads(raw_root):
    """monodepth2's lines name no extension and its copy of the raw data holds JPEGs: every
    frame failed on '<frame>.png: image file not found'."""
    split = raw_root / "test_files.txt"
    png = raw_root / "2011_09_26" / DRIVE / "image_02" / "data" / f"{FRAME}.png"
    reference = KITTIDepth(raw_root, files=split)[0]
    cv2.imwrite(str(png.with_suffix(".jpg")), cv2.imread(str(png)))
    png.unlink()
    record = KITTIDepth(raw_root, files=split)[0]
    assert record["image"].shape == reference["image"].shape
    assert np.abs(record["image"].astype(int) - reference["image"]).mean() < 8  # JPEG's loss
    np.testing.assert_array_equal(record["depth"], reference["depth"])


def test_object_layout_rejects_png_source(obj_root):
    """A user's source is a DatasetError (one line, exit 2) naming the config key, not a bare
    ValueError's traceback."""
    with pytest.raises(
        DatasetError, match=r"source='png' \(config\.data\.depth_source\).*no depth PNGs"
    ):
        KITTIDepth(obj_root, source="png")
    with pytest.raises(DatasetError, match=r"source='velo' \(config\.data\.depth_source\)"):
        KITTIDepth(obj_root, source="velo")


def test_object_split_needs_its_list_or_all(obj_root, tmp_path):
    """A split of several (build_dataset's split=) without a frame list is refused, naming
    <root>/<split>.txt and data.split_files: it would read the same frames as every other split."""
    with pytest.raises(
        DatasetError, match=r"split 'val'.*training/val\.txt.*data\.split_files\['val'\]='all'"
    ):
        KITTIDepth(obj_root, split="val")
    assert len(KITTIDepth(obj_root, files="all", split="val")) == 3  # read whole, on purpose
    (tmp_path / "val.txt").write_text("000002\n")
    val = KITTIDepth(obj_root, files=tmp_path / "val.txt", split="val")
    assert [val[i]["id"] for i in range(len(val))] == ["000002"]
    assert len(KITTIDepth(obj_root)) == 3  # one folder read alone: every frame, as before


def test_object_benchmark_parent_folder_is_named(obj_root, shared_data, tmp_path):
    """data.root one level (or a download) above training/: the hint names the folder to use."""
    for root in (obj_root.parent, shared_data / "kitti_object_kuixu"):
        with pytest.raises(DatasetError) as e:
            KITTIDepth(root)
        assert not isinstance(e.value, MissingSplitList)  # not the raw layout's list message
        assert "object layout wants the training/ or testing/ folder holding image_2/, " in str(
            e.value
        ) and f"(data.root={obj_root})" in str(e.value)
    stereo = shared_data / "kitti2015_stereo_sttr" / "training"  # image_2/, no calib/
    with pytest.raises(DatasetError, match=r"training: holds image_2/ but no calib/"):
        KITTIDepth(stereo)
    for d in ("image_2", "calib"):  # no velodyne/: named when opened, not frame by frame
        shutil.copytree(obj_root / d, tmp_path / d)
    with pytest.raises(DatasetError, match=r"velodyne: folder not found"):
        KITTIDepth(tmp_path)


def test_an_inverted_velodyne_transform_is_refused(obj_root, tmp_path):
    """Tr_velo_to_cam written as the camera-to-Velodyne transform is a rotation as well, so it
    read and projected the points beside the car into the image; refused now, naming the file,
    the field and where the Velodyne's axes went."""
    for d in ("image_2", "velodyne"):
        (tmp_path / d).symlink_to(obj_root / d)
    shutil.copytree(obj_root / "calib", tmp_path / "calib")
    calib_file = tmp_path / "calib" / "000000.txt"
    Tr = read_calib(calib_file)["Tr_velo_to_cam"].reshape(3, 4)
    R, T = Tr[:, :3], Tr[:, 3]
    inverse = np.concatenate([R.T, (-R.T @ T)[:, None]], 1)
    lines = calib_file.read_text().splitlines()
    lines = [
        "Tr_velo_to_cam: " + " ".join(f"{v:.12e}" for v in inverse.ravel())
        if line.startswith("Tr_velo_to_cam:") else line
        for line in lines
    ]  # fmt: skip
    calib_file.write_text("\n".join(lines) + "\n")
    ds = KITTIDepth(tmp_path)
    assert (ds[1]["depth"] > 0).sum() > 15000  # the other frames' calibrations read as before
    with pytest.raises(DatasetError, match=r"calib/000000\.txt: calibration field "
                       r"'Tr_velo_to_cam' takes the Velodyne's forward axis \(x\) to camera "
                       r"direction \[-?0\.0\d*, -1\.0, -?0\.0\d*\] .*a camera-to-Velodyne "
                       r"transform \(invert it"):  # fmt: skip
        ds[0]


def test_pipeline_finds_the_split_list_beside_the_data_or_names_where_it_goes(raw_root):
    from transpose_jax.config import ConfigError
    from transpose_jax.data import pipeline

    data = dict(dataset="kitti", root=str(raw_root), split_files={})
    with pytest.raises(ConfigError, match=r"split 'val'.*val\.txt.*data\.split_files\['val'\]"):
        pipeline.build_dataset(data, "val")
    shutil.copy(raw_root / "test_files.txt", raw_root / "val.txt")
    ds = pipeline.build_dataset(data, "val")
    assert len(ds) == 1 and ds[0]["id"] == f"{DRIVE}/image_02/{FRAME}"


def test_pipeline_refuses_an_object_split_without_its_list(obj_root):
    from transpose_jax.data import pipeline

    data = dict(dataset="kitti", root=str(obj_root), split_files={})
    with pytest.raises(DatasetError, match=r"split 'val'.*val\.txt.*data\.split_files\['val'\]"):
        pipeline.build_dataset(data, "val")
    assert len(pipeline.build_dataset({**data, "split_files": {"val": "all"}}, "val")) == 3


def test_a_list_that_selects_no_frame_is_named(obj_root, raw_root, tmp_path):
    """An empty frame list (or one whose every entry has no depth PNG) is refused naming the
    list, not handed on as a dataset of 0 records (the loader's error names no file)."""
    (tmp_path / "empty.txt").write_text("\n")
    with pytest.raises(DatasetError, match=r"empty\.txt: lists no frame ids"):
        KITTIDepth(obj_root, files=tmp_path / "empty.txt")
    with pytest.raises(DatasetError, match=r"data\.split_files\['val'\]: lists no frame ids"):
        KITTIDepth(obj_root, files=[], split="val")
    with pytest.raises(DatasetError, match=r"empty\.txt: lists no frames"):
        KITTIDepth(raw_root, files=tmp_path / "empty.txt")
    image = f"2011_09_26/{DRIVE}/image_02/data/{FRAME}.png"
    (tmp_path / "none.txt").write_text(f"{image} None 721.5377\n")
    with pytest.raises(DatasetError, match=r"none\.txt: none of its 1 entries has a depth PNG"):
        KITTIDepth(raw_root, files=tmp_path / "none.txt")
    assert len(KITTIDepth(raw_root, files=tmp_path / "none.txt", source="velodyne")) == 1


def test_a_frame_listed_twice_is_refused(obj_root, raw_root, tmp_path):
    """A repeated list entry would be trained on twice an epoch and count twice in every depth
    metric (per-image means); the list and both entries are named."""
    (tmp_path / "twice.txt").write_text("000001\n000002\n000001\n")
    with pytest.raises(DatasetError, match=r"twice\.txt: frame id 000001 is listed twice "
                                           r"\(entries 1 and 3\)"):  # fmt: skip
        KITTIDepth(obj_root, files=tmp_path / "twice.txt")
    with pytest.raises(DatasetError, match=r"data\.split_files\['val'\]: frame id 000002 is"):
        KITTIDepth(obj_root, files=["000002", "000002"], split="val")
    line = f"2011_09_26/{DRIVE}/image_02/data/{FRAME}.png None 721.5377\n"
    (tmp_path / "raw_twice.txt").write_text(line + line)
    with pytest.raises(DatasetError, match=rf"raw_twice\.txt: image .*{FRAME}\.png is listed"):
        KITTIDepth(raw_root, files=tmp_path / "raw_twice.txt", source="velodyne")


def test_nearest_point_wins_whatever_the_scan_order():
    """Several returns on one pixel: the nearest is kept, in either order of the scan."""
    P = np.array([[100.0, 0, 2, 0], [0, 100.0, 2, 0], [0, 0, 1, 0]])
    R_rect, Tr = np.eye(3), np.hstack([np.eye(3), np.zeros((3, 1))])
    # Camera-frame points (Tr = identity): three on pixel (u, v) = (2, 2), one on (3, 2).
    scan = np.array([[0.0, 0, 5], [0, 0, 2], [0, 0, 9], [0.03, 0, 3]])
    for order in ([0, 1, 2, 3], [3, 2, 1, 0], [1, 0, 2, 3]):
        depth = velodyne_to_depth(scan[order], P, R_rect, Tr, (5, 5))
        expected = np.zeros((5, 5), np.float32)
        expected[2, 2], expected[2, 3] = 2.0, 3.0
        np.testing.assert_array_equal(depth, expected)


def test_right_camera_frames_project_through_p_rect_03(raw_root, obj_root):
    """A monodepth2 'r' line reads image_03 and projects the scan through P_rect_03 (its own
    baseline), not the left camera's P_rect_02."""
    date = raw_root / "2011_09_26"
    right = date / DRIVE / "image_03" / "data"
    right.mkdir(parents=True)
    shutil.copy(date / DRIVE / "image_02" / "data" / f"{FRAME}.png", right / f"{FRAME}.png")
    (raw_root / "right.txt").write_text(f"2011_09_26/{DRIVE} 69 r\n")
    r = KITTIDepth(raw_root, files=raw_root / "right.txt", source="velodyne")[0]
    assert r["id"] == f"{DRIVE}/image_03/{FRAME}"
    calib = read_calib(obj_root / "calib" / "000001.txt")
    P3 = calib["P3"].reshape(3, 4)
    np.testing.assert_allclose(r["K"], P3[:, :3], rtol=1e-10)
    scan = read_scan(obj_root / "velodyne" / "000001.bin")
    want = velodyne_to_depth(scan, P3, calib["R0_rect"].reshape(3, 3),
                             calib["Tr_velo_to_cam"].reshape(3, 4), r["depth"].shape)  # fmt: skip
    np.testing.assert_array_equal(r["depth"], want)
    left = velodyne_to_depth(scan, calib["P2"].reshape(3, 4), calib["R0_rect"].reshape(3, 3),
                             calib["Tr_velo_to_cam"].reshape(3, 4), r["depth"].shape)  # fmt: skip
    assert not np.array_equal(want, left)  # the baselines differ


def test_a_point_lands_in_the_pixel_whose_centre_is_nearest():
    """Pixel centres at integer coordinates: u = 2.6 lands in column 3, u = 2.4 in column 2."""
    P = np.array([[100.0, 0, 2, 0], [0, 100.0, 2, 0], [0, 0, 1, 0]])
    R_rect, Tr = np.eye(3), np.hstack([np.eye(3), np.zeros((3, 1))])
    scan = np.array([[0.006, 0.006, 1.0], [0.004, -0.004, 2.0]])  # (u, v) = (2.6, 2.6), (2.4, 1.8)
    depth = velodyne_to_depth(scan, P, R_rect, Tr, (5, 5))
    expected = np.zeros((5, 5), np.float32)
    expected[3, 3], expected[2, 2] = 1.0, 2.0
    np.testing.assert_array_equal(depth, expected)
