"""Posed photos: BOP scene, COLMAP text model and JSON/CSV tables, with errors naming file:line."""

import json

import cv2
import numpy as np
import pytest

from effgrot_jax import conventions
from effgrot_jax.datasets import posed

W, H = 80, 60
ROTATIONS = conventions.quaternion_to_matrix(np.random.default_rng(0).normal(size=(3, 4)))


def _write_image(path, value=128):
    path.parent.mkdir(parents=True, exist_ok=True)
    image = np.full((H, W, 3), value, np.uint8)
    cv2.rectangle(image, (30, 20), (50, 40), (255, 0, 0), -1)
    cv2.imwrite(str(path), image)
    return path


def _table(tmp_path, rows, suffix=".json"):
    for i in range(3):
        _write_image(tmp_path / "photos" / f"{i}.png")
    path = tmp_path / f"poses{suffix}"
    if suffix == ".json":
        path.write_text("[\n" + ",\n".join(json.dumps(r) for r in rows) + "\n]\n")
    else:
        path.write_text("\n".join(rows) + "\n")
    return path


def _row(i, **extra):
    return {"image": f"photos/{i}.png", "R": ROTATIONS[i].tolist(), **extra}


def test_json_table_reads_rotations_boxes_intrinsics(tmp_path):
    q = conventions.matrix_to_quaternion(ROTATIONS[2])
    path = _table(
        tmp_path,
        [
            _row(0, box=[10, 5, 70, 55]),
            _row(1, K=[100, 100, 39.5, 29.5]),
            {"image": "photos/2.png", "quaternion": q.tolist()},
        ],
    )
    photos = posed.read_posed_photos(path)
    assert [p.image.name for p in photos] == ["0.png", "1.png", "2.png"]
    np.testing.assert_allclose(np.stack([p.rotation for p in photos]), ROTATIONS, atol=1e-9)
    assert photos[0].box == (10, 5, 70, 55) and photos[1].K[0, 2] == 39.5 and photos[2].K is None
    assert photos[1].source == f"{path}:3"


def test_table_in_another_convention_is_converted(tmp_path):
    R_blender = conventions.from_opencv(ROTATIONS[0], "blender")
    path = _table(tmp_path, [{"image": "photos/0.png", "R": R_blender.ravel().tolist()}])
    (photo,) = posed.read_posed_photos(path, convention="blender")
    np.testing.assert_allclose(photo.rotation, ROTATIONS[0], atol=1e-9)


@pytest.mark.parametrize(
    "bad, message",
    [
        ({"R": (np.eye(3) * 2).tolist()}, "not a rotation"),
        ({"R": np.diag([1.0, 1, -1]).tolist()}, "reflection"),
        ({"R": [1, 0, 0]}, "9 finite numbers"),
        ({"quaternion": [0.5, 0, 0, 0]}, "not a unit quaternion"),
        ({"box": [10, 5, 90, 55]}, "not inside the 80x60 image"),
        ({"image": "photos/missing.png"}, "does not exist"),
        ({"K": [0, 100, 40, 30]}, "positive focal"),
        ({"colour": "red"}, "unknown columns"),
    ],
)
def test_bad_table_rows_name_the_file_and_line(tmp_path, bad, message):
    row = {**_row(1), **bad}
    if "quaternion" in bad:
        del row["R"]
    path = _table(tmp_path, [_row(0), row])
    with pytest.raises(ValueError, match=message) as error:
        posed.read_posed_photos(path)
    assert f"{path}:3" in str(error.value)


def test_csv_table(tmp_path):
    cells = lambda a: " ".join(f"{v:.9f}" for v in np.ravel(a))  # noqa: E731
    rows = ["image,R,box", f"photos/0.png,{cells(ROTATIONS[0])},0 0 80 60", f"photos/1.png,{cells(ROTATIONS[1])},"]
    photos = posed.read_posed_photos(_table(tmp_path, rows, ".csv"))
    np.testing.assert_allclose(photos[0].rotation, ROTATIONS[0], atol=1e-8)
    assert photos[0].box == (0, 0, 80, 60) and photos[1].box is None
    bad = _table(tmp_path, rows + [f"photos/2.png,{cells(np.eye(3) * 3)},"], ".csv")
    with pytest.raises(ValueError, match=f"{bad}:4: `R` is not a rotation"):
        posed.read_posed_photos(bad)


def _colmap(tmp_path, image_lines, camera_line="1 PINHOLE 80 60 100 110 40 30"):
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    (model / "cameras.txt").write_text(f"# Camera list\n{camera_line}\n")
    (model / "images.txt").write_text(
        "# Image list with two lines of data per image:\n" + "\n".join(image_lines) + "\n"
    )
    for i in range(3):
        _write_image(tmp_path / "images" / f"im{i}.png")
    return model


def _colmap_line(i, camera=1):
    q = conventions.matrix_to_quaternion(ROTATIONS[i])
    return f"{i + 1} {' '.join(f'{v:.12f}' for v in q)} 0.1 0.2 3.0 {camera} im{i}.png"


def test_colmap_model(tmp_path):
    lines = [_colmap_line(0), "10.0 20.0 -1 30.5 5.0 7", _colmap_line(1), "", _colmap_line(2)]
    photos = posed.read_posed_photos(_colmap(tmp_path, lines))
    assert [p.image.name for p in photos] == ["im0.png", "im1.png", "im2.png"]
    np.testing.assert_allclose(np.stack([p.rotation for p in photos]), ROTATIONS, atol=1e-9)
    np.testing.assert_allclose(photos[0].K, [[100, 0, 40], [0, 110, 30], [0, 0, 1]])


def test_colmap_errors(tmp_path):
    model = _colmap(tmp_path, [_colmap_line(0), "", _colmap_line(1, camera=7), ""])
    with pytest.raises(ValueError, match=r"images.txt:4: camera 7 is not in"):
        posed.read_posed_photos(model)
    other = _colmap(tmp_path / "b", [_colmap_line(0)], camera_line="1 PINHOLE 640 480 100 100 320 240")
    with pytest.raises(ValueError, match=r"images.txt:2: image .* is 80x60, but camera 1 is 640x480"):
        posed.read_posed_photos(other)


def _bop(tmp_path, with_camera=(0, 1)):
    scene = tmp_path / "000001"
    gt = {str(i): [{"obj_id": 5, "cam_R_m2c": ROTATIONS[i].ravel().tolist(), "cam_t_m2c": [0, 0, 500]}] for i in (0, 1)}
    camera = {str(i): {"cam_K": [100, 0, 39.5, 0, 100, 29.5, 0, 0, 1], "depth_scale": 1.0} for i in with_camera}
    info = {str(i): [{"bbox_obj": [30, 20, 21, 21], "bbox_visib": [30, 20, 21, 21]}] for i in (0, 1)}
    for name, data in (("scene_gt", gt), ("scene_camera", camera), ("scene_gt_info", info)):
        (scene / f"{name}.json").parent.mkdir(parents=True, exist_ok=True)
        (scene / f"{name}.json").write_text(json.dumps(data, indent=2))
    for i in (0, 1):
        _write_image(scene / "rgb" / f"{i:06d}.png")
    return scene


def test_bop_scene(tmp_path):
    photos = posed.read_posed_photos(_bop(tmp_path))
    np.testing.assert_allclose(np.stack([p.rotation for p in photos]), ROTATIONS[:2], atol=1e-9)
    assert photos[1].box == (30, 20, 51, 41) and photos[1].K[0, 0] == 100
    with pytest.raises(ValueError, match="object 3 is not annotated"):
        posed.read_posed_photos(tmp_path / "000001", obj_id=3)


def test_bop_scene_missing_camera_names_the_line(tmp_path):
    scene = _bop(tmp_path, with_camera=(0,))
    with pytest.raises(ValueError, match=r"scene_gt.json:\d+: image 1 has no entry in .*scene_camera.json"):
        posed.read_posed_photos(scene)


def test_json_entries_give_the_line_of_each_entry(tmp_path):
    path = tmp_path / "a.json"
    path.write_text('{\n  "3": [1,\n 2],\n\n  "10": {"x": "}"}\n}')
    assert posed.json_entries(path) == [("3", [1, 2], 2), ("10", {"x": "}"}, 5)]
    path.write_text("[1,\n 2,\n")
    with pytest.raises(ValueError, match=r"a.json:3: not valid JSON"):
        posed.json_entries(path)


def test_crops_centred_masked_and_off_centre_corrected(tmp_path):
    mask = np.zeros((H, W), np.uint8)
    mask[20:41, 30:51] = 255
    _write_image(tmp_path / "photos" / "0.png")
    cv2.imwrite(str(tmp_path / "m.png"), mask)
    K = np.array([[100.0, 0, 40], [0, 100, 30], [0, 0, 1]])
    photo = posed.PosedPhoto(tmp_path / "photos" / "0.png", np.eye(3), None, K, tmp_path / "m.png", "test:1")
    crop, R_ray = posed.cut_crop(photo, 32, margin=0.25)
    assert crop.shape == (32, 32, 3)
    assert crop[16, 16, 2] == 255 and crop[1, 1].max() == 0  # the object, on black
    np.testing.assert_allclose(R_ray, np.eye(3), atol=0.01)  # centred: the crop camera is the camera
    _, R_corner = posed.cut_crop(photo._replace(box=(0, 0, 20, 20), mask=None), 32)
    ray = np.linalg.solve(K, [9.5, 9.5, 1.0])
    np.testing.assert_allclose(R_corner[:, 2], ray / np.linalg.norm(ray), atol=5e-3)  # turned onto the box
    views = posed.load_posed_views([photo._replace(box=(0, 0, 20, 20), mask=None)], 32)
    np.testing.assert_allclose(views.rotations[0], R_corner.T, atol=1e-6)  # labels in the crop camera
