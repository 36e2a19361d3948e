"""The synthetic generator's tables wearing a user's photos (``backgrounds``)."""

from __future__ import annotations

import json
import pathlib
import shutil

import cv2
import numpy as np
import pytest

from transpose_jax.data import backgrounds, pipeline, synthetic

SMALL = dict(num_images=4, image_size=(48, 64), objects_per_image=(1, 2), progress=False,
             split_fractions=(1.0, 0.0, 0.0), rgb_noise=0.0)  # fmt: skip


def _photos(folder: pathlib.Path) -> pathlib.Path:
    """Two photos: plain red and plain blue (BGR on disk)."""
    folder.mkdir(parents=True)
    cv2.imwrite(str(folder / "red.png"), np.tile(np.uint8([0, 0, 230]), (30, 40, 1)))
    cv2.imwrite(str(folder / "blue.jpg"), np.tile(np.uint8([230, 0, 0]), (30, 40, 1)))
    (folder / "notes.txt").write_text("not a photo")
    return folder


def _table_pixels(root: pathlib.Path, im: int) -> np.ndarray:
    """RGB [n, 3] of image ``im``'s pixels that no object's full mask covers."""
    scene = root / "train" / "000000"
    rgb = cv2.imread(str(scene / "rgb" / f"{im:06d}.png"))[:, :, ::-1].astype(float)
    covered = np.zeros(rgb.shape[:2], bool)
    for mask in scene.glob(f"mask/{im:06d}_*.png"):
        covered |= cv2.imread(str(mask), cv2.IMREAD_GRAYSCALE) > 0
    return rgb[~covered]


def test_tables_wear_the_photos_and_the_scenes_stay_the_same(tmp_path):
    """Every table is one of the photos (red or blue, lit), the objects and poses those of the
    same seed without them; the photos are copied into the dataset."""
    folder = _photos(tmp_path / "photos")
    assert [p.name for p in backgrounds.photo_files(folder)] == ["blue.jpg", "red.png"]
    plain = synthetic.generate(tmp_path / "plain", **SMALL)
    photo = synthetic.generate(tmp_path / "photo", backgrounds=folder, **SMALL)
    for name in ("scene_gt.json", "scene_gt_info.json"):
        scene = "train/000000/" + name
        assert (photo / scene).read_text() == (plain / scene).read_text()
    seen = set()
    for im in range(4):
        table = _table_pixels(photo, im).mean(axis=0)
        assert table[1] < 0.2 * max(table[0], table[2]), table  # no green: a photo, not a pattern
        seen.add("red" if table[0] > table[2] else "blue")
        assert _table_pixels(plain, im)[:, 1].mean() > 5  # the patterns have green in them
    assert seen  # (which photos the four images drew is the seed's)
    assert sorted(p.name for p in (photo / "backgrounds").iterdir()) == ["blue.jpg", "red.png"]
    params = json.loads((photo / "synthetic.json").read_text())["params"]
    assert params["backgrounds"] == str(folder.absolute())
    assert params["backgrounds_digest"] == backgrounds.digest(folder)


def test_reuse_moved_and_changed_photos(tmp_path):
    folder = _photos(tmp_path / "photos")
    root = synthetic.ensure(tmp_path / "ds", backgrounds=folder, **SMALL)
    moved = tmp_path / "moved"
    shutil.copytree(folder, moved)
    assert synthetic.ensure(root, backgrounds=moved, **SMALL) == root  # the same photos
    cv2.imwrite(str(moved / "red.png"), np.zeros((30, 40, 3), np.uint8))
    with pytest.raises(synthetic.DatasetMismatch, match="backgrounds_digest"):
        synthetic.ensure(root, backgrounds=moved, **SMALL)
    with pytest.raises(synthetic.DatasetMismatch, match="backgrounds"):
        synthetic.ensure(root, **SMALL)  # the same settings without photos: another dataset


def test_background_errors_name_the_folder_or_file(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"backgrounds: .*empty: holds no photo"):
        synthetic.generate(tmp_path / "out", backgrounds=tmp_path / "empty", **SMALL)
    with pytest.raises(ValueError, match=r"backgrounds: .*absent: not a folder"):
        synthetic.generate(tmp_path / "out", backgrounds=tmp_path / "absent", **SMALL)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "cut.png").write_bytes(b"\x89PNG\r\n\x1a\n cut short")
    with pytest.raises(ValueError, match=r"backgrounds: .*cut\.png: cannot decode the photo"):
        synthetic.generate(tmp_path / "out", backgrounds=tmp_path / "bad", **SMALL)  # at once
    assert not (tmp_path / "out.partial").exists()  # refused before any rendering
    deep = tmp_path / "deep"
    deep.mkdir()
    cv2.imwrite(str(deep / "camera.tif"), np.full((8, 8, 3), 40000, np.uint16))  # 16 bits
    (photo,) = backgrounds.load_photos(deep)
    assert photo.dtype == np.uint8 and (photo == 40000 >> 8).all()
    # a 12-bit sensor's values, and 8-bit ones stored in 16 bits (>> 8 made those black)
    cv2.imwrite(str(deep / "camera.tif"), np.full((8, 8, 3), 3000, np.uint16))
    cv2.imwrite(str(deep / "scan.png"), np.full((8, 8, 3), 200, np.uint16))
    assert [int(p[0, 0, 0]) for p in backgrounds.load_photos(deep)] == [3000 >> 4, 200]
    large = tmp_path / "large"
    large.mkdir()
    cv2.imwrite(str(large / "big.png"), np.zeros((1500, 3000, 3), np.uint8))
    assert backgrounds.load_photos(large)[0].shape == (512, 1024, 3)


def test_config_data_backgrounds_and_the_datasets_copy(tmp_path):
    """data.backgrounds renders with the photos; with the folder gone (evaluating elsewhere)
    the dataset's copy stands in and the dataset is reused."""
    folder = _photos(tmp_path / "photos")
    data = dict(dataset="synthetic", root=str(tmp_path / "ds"), preset="fruit",
                backgrounds=str(folder), num_images=(3, 1, 1), render_size=(24, 32),
                seed=0)  # fmt: skip
    pipeline.build_dataset(data, "train")
    stamp = (tmp_path / "ds" / "synthetic.json").stat().st_mtime_ns
    shutil.rmtree(folder)
    assert len(pipeline.build_dataset(data, "test")) == 1
    assert (tmp_path / "ds" / "synthetic.json").stat().st_mtime_ns == stamp


def test_a_photo_is_laid_unmirrored():
    """A plane seen straight on shows one tile of the photo as stored: its top-left quadrant at
    the view's top-left (the tables showed the photos mirrored top to bottom)."""
    from transpose_jax.data import render, scene

    normal, point = np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 1.0])
    e1 = np.array([1.0, 0.0, 0.0])
    plane = render.Plane(normal, point, np.stack([e1, np.cross(normal, e1)]))
    photo = np.zeros((64, 64, 3), np.uint8)  # row 0 = top
    photo[:32, :32], photo[:32, 32:] = [255, 0, 0], [0, 255, 0]
    photo[32:, :32], photo[32:, 32:] = [0, 0, 255], [255, 255, 255]
    bg = scene.Background("planks", np.zeros((2, 3)), 0.1, 0.0, 0, photo=photo, photo_width=0.4)
    # one tile spans x 0..0.4 m and, the camera's y growing down the image, y -0.4..0 m
    quadrants = {(0.1, -0.3): [1, 0, 0], (0.3, -0.3): [0, 1, 0], (0.1, -0.1): [0, 0, 1],
                 (0.3, -0.1): [1, 1, 1]}  # fmt: skip
    for (x, y), want in quadrants.items():
        coords = render.plane_coords(plane, np.array([[x, y, 1.0]]))
        np.testing.assert_allclose(scene.background_albedo(bg, coords)[0], want, atol=1e-6)
