"""data_gen render-bop: a tiny BOP-format dataset of full frames, read back by the BOP loader."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from conftest import all_files  # noqa: E402

from data_gen import writer  # noqa: E402
from data_gen.__main__ import main  # noqa: E402
from effgrot_jax import crop_camera, rotations  # noqa: E402
from effgrot_jax.datasets import bop, renders  # noqa: E402

ARGS = [
    "--procedural",
    "1",
    "--cylinders",
    "1",
    "--train-views",
    "3",
    "--test-views",
    "4",
    "--width",
    "160",
    "--height",
    "120",
    "--focal",
    "80",
    "--twin-size",
    "32",
    "--seed",
    "3",
    "--no-progress",
]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("bopgen")
    assert main(["render-bop", "--out", str(root / "bop"), "--centred-twin", str(root / "twin"), *ARGS]) == 0
    return root / "bop", root / "twin"


def test_writes_the_bop_layout_with_symmetries_for_the_cylinder(dataset):
    root, _ = dataset
    info = json.loads((root / "models" / "models_info.json").read_text())
    assert set(info) == {"1", "2"}
    assert "symmetries_continuous" not in info["1"] and info["2"]["symmetries_continuous"][0]["axis"] == [0, 0, 1]
    mesh = trimesh.load(root / "models" / "obj_000002.ply")
    assert abs(np.linalg.norm(mesh.vertices, axis=1).max() * 2 - info["2"]["diameter"]) < 1.0
    for split, views in (("train", 3), ("test", 4)):
        gt = json.loads((root / split / "000001" / "scene_gt.json").read_text())
        gt_info = json.loads((root / split / "000001" / "scene_gt_info.json").read_text())
        camera = json.loads((root / split / "000001" / "scene_camera.json").read_text())
        assert len(gt) == len(gt_info) == len(camera) == views and gt["0"][0]["obj_id"] == 1
        assert gt_info["0"][0]["visib_fract"] == 1.0 and gt_info["0"][0]["bbox_obj"][2] > 10
        assert (root / split / "000001" / "mask_visib" / f"{views - 1:06d}_000000.png").is_file()
    assert json.loads((root / "camera.json").read_text())["width"] == 160


def test_the_crop_cameras_of_the_frames_are_the_centred_twins_cameras(dataset):
    root, twin = dataset
    gt = json.loads((root / "test" / "000001" / "scene_gt.json").read_text())
    K = np.reshape(json.loads((root / "test" / "000001" / "scene_camera.json").read_text())["0"]["cam_K"], (3, 3))
    R = np.stack([np.reshape(gt[str(v)][0]["cam_R_m2c"], (3, 3)) for v in range(4)])
    t = np.stack([gt[str(v)][0]["cam_t_m2c"] for v in range(4)])
    origin_px = (t @ K.T)[:, :2] / (t @ K.T)[:, 2:]
    centred = renders.open_renders(twin).load("obj_000001")
    np.testing.assert_allclose(crop_camera.to_crop_camera(R, K, origin_px), centred.rotations, atol=1e-5)
    off_axis = np.degrees(np.arccos(t[:, 2] / np.linalg.norm(t, axis=1)))
    assert off_axis.max() > 15.0  # the objects are placed away from the principal point
    # Through the loader: the crop camera of the box centre, a few degrees from the one of the object's
    # origin (where the box centre is not the origin's image), unlike the raw labels.
    loaded = bop.load_bop_views(root, 1, "test", crop_size=32)
    near = np.asarray(rotations.geodesic_angle_deg(loaded.rotations, centred.rotations))
    raw = np.asarray(rotations.geodesic_angle_deg(R.astype(np.float32), centred.rotations))
    assert near.max() < 6.0 and raw.max() > 15.0, (near, raw)
    assert bop.load_bop_views(root, 2, "test", crop_size=32).symmetries.shape == (360 * 2, 3, 3)


def test_rerun_resumes_and_other_settings_are_refused(dataset, capsys):
    root, twin = dataset
    before = (root / "test" / "000002" / "rgb" / "000000.png").read_bytes()
    assert main(["render-bop", "--out", str(root), "--centred-twin", str(twin), *ARGS]) == 0
    assert "0 frames rendered" in capsys.readouterr().out
    assert (root / "test" / "000002" / "rgb" / "000000.png").read_bytes() == before
    assert main(["render-bop", "--out", str(root), *ARGS[:-3], "--seed", "4"]) == 2
    assert main(["render-bop", "--out", str(root / "x"), *ARGS, "--focal", "900"]) == 2


def test_resume_removes_what_a_killed_run_left_mid_write(dataset, tmp_path):
    root, twin = (tmp_path / "bop", tmp_path / "twin")
    shutil.copytree(dataset[0], root)
    shutil.copytree(dataset[1], twin)
    expected = all_files(tmp_path)
    shutil.rmtree(root / "test" / "000002")
    leftovers = [
        root / "test" / f"{writer.TMP_PREFIX}000002-123" / "rgb" / "000000.png",
        root / "models" / f"{writer.TMP_PREFIX}obj_000002.ply-123",
        twin / "objects" / f"{writer.TMP_PREFIX}obj_000002-123" / "views" / "0000.png",
        root / "models" / ".models_info.json.abcd1234.tmp",
        twin / ".manifest.json.abcd1234.tmp",
    ]
    for path in leftovers:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"half written")
    assert main(["render-bop", "--out", str(root), "--centred-twin", str(twin), *ARGS]) == 0
    got = all_files(tmp_path)
    assert sorted(got) == sorted(expected), sorted(set(got) ^ set(expected))
    differ = [name for name in expected if got[name] != expected[name]]
    assert differ == ["twin/manifest.json"]  # it names its BOP folder, here another one
    manifests = [json.loads(files["twin/manifest.json"]) for files in (got, expected)]
    for manifest in manifests:
        del manifest["settings"]["centred_twin_of"]
    assert manifests[0] == manifests[1]
