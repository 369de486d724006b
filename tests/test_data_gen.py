"""data_gen: conventions, crops, determinism, resume after kill -9, failed meshes, mesh layouts."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import chex
import cv2
import numpy as np
import pytest
import trimesh

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from conftest import all_files  # noqa: E402

from data_gen import cameras, job, meshes, procedural, procedural_v2, procedural_v3, writer  # noqa: E402
from data_gen.__main__ import main, parser, settings_from_args  # noqa: E402
from effgrot_jax.datasets.renders import open_renders  # noqa: E402
from effgrot_jax.files import write_atomic  # noqa: E402
from effgrot_jax.rotations import check_rotations  # noqa: E402

SEED = 3
SETTINGS = job.Settings(procedural=4, views=8, size=64, split_fractions=(0.5, 0.25, 0.25))
KILL_SETTINGS = ["--procedural", "8", "--views", "6", "--size", "32", "--seed", "5"]


def _hits(uv: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """(V, N) bool: does the rounded crop pixel of each projected point lie on the mask (V, S, S)?"""
    size = masks.shape[-1]
    ij = np.round(uv).astype(int)
    inside = np.all((ij >= 0) & (ij < size), axis=-1)
    view = np.broadcast_to(np.arange(len(uv))[:, None], inside.shape)
    hits = np.zeros(inside.shape, bool)
    hits[inside] = masks[view[inside], ij[..., 1][inside], ij[..., 0][inside]]
    return hits


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("renders")
    job.run(SETTINGS, SEED, out, workers=1, progress=False)
    return out


def test_manifest_lists_what_was_made(rendered):
    manifest = json.loads((rendered / "manifest.json").read_text())
    assert manifest["format"] == "effgrot-renders" and manifest["format_version"] == 1
    assert manifest["seed"] == SEED and manifest["complete"] is True and manifest["failed"] == []
    assert manifest["settings"]["render_size"] == 128 and manifest["settings"]["elevation"] == [-10.0, 80.0]
    names = [o["name"] for o in manifest["objects"]]
    assert names == [f"proc_{i:06d}" for i in range(4)]
    assert sorted(o["split"] for o in manifest["objects"]) == ["test", "train", "train", "val"]
    assert sorted(p.name for p in (rendered / "objects").iterdir()) == names
    for name in names:
        views = sorted(p.name for p in (rendered / "objects" / name / "views").iterdir())
        assert views == [f"{v:04d}.png" for v in range(8)]
        png = cv2.imread(str(rendered / "objects" / name / "views" / "0000.png"), cv2.IMREAD_UNCHANGED)
        assert png.shape == (64, 64, 4)


def test_stored_cameras(rendered):
    cams = open_renders(rendered).cameras("proc_000001")
    R = check_rotations(cams["R"])  # raises if not rotations
    chex.assert_shape(R, (8, 3, 3))
    np.testing.assert_allclose(np.linalg.det(cams["R"]), 1.0, atol=1e-9)
    distance = np.linalg.norm(cams["t"], axis=-1)  # the object's centre is the origin
    assert np.all((distance >= 2.7 - 1e-9) & (distance <= 3.3 + 1e-9))
    centres = -np.einsum("vji,vj->vi", cams["R"], cams["t"])  # camera centres in object axes (z up)
    elevation = np.degrees(np.arcsin(centres[:, 2] / distance))
    assert np.all((elevation >= -10 - 1e-6) & (elevation <= 80 + 1e-6))
    assert np.all(cams["R"][:, 1, 2] <= 1e-9)  # roll 0: the object's up axis points up in the image
    assert int(cams["render_size"]) == 128
    chex.assert_shape(cams["K"], (8, 3, 3))
    side = cams["crop_box"][:, 2] - cams["crop_box"][:, 0]
    np.testing.assert_array_equal(side, cams["crop_box"][:, 3] - cams["crop_box"][:, 1])


def test_object_centred_in_crop(rendered):
    ds = open_renders(rendered)
    for name in ds.object_names():
        masks = ds.load(name).masks
        area = masks.mean(axis=(1, 2))
        assert np.all((area > 0.1) & (area < 0.8)), area
        yy, xx = np.mgrid[:64, :64]
        centroid = np.stack([(masks * xx).sum((1, 2)), (masks * yy).sum((1, 2))], -1) / masks.sum((1, 2))[:, None]
        assert np.abs(centroid - 31.5).max() < 0.1 * 64
        rows, cols = np.any(masks, axis=2), np.any(masks, axis=1)
        for v in range(len(masks)):  # tight box centred to within a crop pixel
            ys, xs = np.nonzero(rows[v])[0], np.nonzero(cols[v])[0]
            assert abs((xs[0] + xs[-1]) / 2 - 31.5) <= 1.5 and abs((ys[0] + ys[-1]) / 2 - 31.5) <= 1.5


def test_convention_projected_vertices_fall_on_mask(rendered):
    ds = open_renders(rendered)
    for spec in job.list_objects(SETTINGS):
        geometry, _, _ = job.load_object(SETTINGS, SEED, spec)
        points = np.concatenate([p.positions for p in geometry]).astype(np.float64)
        cams, views = ds.cameras(spec.name), ds.load(spec.name)
        # Silhouette vertices sit on the mask's edge: allow one crop pixel.
        masks = np.stack([cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0 for m in views.masks])

        def on_mask(R, points=points, cams=cams, masks=masks):
            uv = cameras.to_crop(cameras.project(points, R, cams["t"], cams["K"]), cams["crop_box"], 64)
            return _hits(uv, masks).mean()

        assert on_mask(cams["R"]) >= 0.95
        assert on_mask(np.swapaxes(cams["R"], 1, 2)) < 0.9  # a wrong convention would be caught


def test_same_seed_same_bytes_other_seed_differs(rendered, tmp_path):
    job.run(SETTINGS, SEED, tmp_path / "again", workers=1, progress=False)
    assert all_files(tmp_path / "again") == all_files(rendered)
    other = job.run(job.Settings(procedural=1, views=8, size=64), SEED + 1, tmp_path / "other", progress=False)
    assert other["objects"]
    assert (tmp_path / "other/objects/proc_000000/views/0000.png").read_bytes() != (
        rendered / "objects/proc_000000/views/0000.png"
    ).read_bytes()


def test_view_seed_renders_other_views_of_the_same_objects(rendered, tmp_path):
    settings = dataclasses.replace(SETTINGS, view_seed=7)
    job.run(settings, SEED, tmp_path / "other_views", progress=False)
    first, other = (np.load(root / "objects/proc_000000/cameras.npz") for root in (rendered, tmp_path / "other_views"))
    assert np.abs(other["R"] - first["R"]).max() > 0.1  # seen from elsewhere
    spec = job.ObjectSpec("proc_000000", "procedural", 0)
    plain, moved = job.object_rngs(SEED, spec), job.object_rngs(SEED, spec, view_seed=7)
    draws = {name: (plain[name].random(4), moved[name].random(4)) for name in plain}
    for name in ("geometry", "view_mode"):  # the same object, tabletop or sphere alike
        np.testing.assert_array_equal(*draws[name])
    assert all(not np.array_equal(*draws[name]) for name in ("cameras", "lights", "backgrounds"))
    manifest, first_manifest = (
        json.loads((root / "manifest.json").read_text()) for root in (tmp_path / "other_views", rendered)
    )
    assert manifest["settings"]["view_seed"] == 7 and "view_seed" not in first_manifest["settings"]
    assert [(o["name"], o["split"], o["views"]) for o in manifest["objects"]] == [
        (o["name"], o["split"], o["views"]) for o in first_manifest["objects"]
    ]  # the same objects in the same splits
    assert (
        settings_from_args(
            parser().parse_args(["render", "--out", "x", "--procedural", "1", "--view-seed", "7"])
        ).view_seed
        == 7
    )


@pytest.mark.slow
def test_resume_after_kill_gives_the_same_bytes(tmp_path):
    clean, resumed = tmp_path / "clean", tmp_path / "resumed"
    command = [sys.executable, "-m", "data_gen", "render", "--no-progress", *KILL_SETTINGS]
    main(["render", "--out", str(clean), "--no-progress", *KILL_SETTINGS])  # in-process, 1 worker
    run = subprocess.Popen(
        [*command, "--out", str(resumed), "--workers", "2"],
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 120
    while not any((resumed / "objects").glob("proc_*")) and time.monotonic() < deadline and run.poll() is None:
        time.sleep(0.02)
    os.killpg(run.pid, signal.SIGKILL)  # the job and its workers, mid-run
    run.wait()
    done = [p for p in (resumed / "objects").glob("proc_*")]
    assert 1 <= len(done) < 8, "the kill came too late to test resuming"
    subprocess.run([*command, "--out", str(resumed), "--workers", "2"], check=True, timeout=300)
    _assert_same_files(resumed, clean)  # same bytes, other worker count, no leftovers


def test_resume_removes_what_a_killed_run_left_mid_write(rendered, tmp_path):
    resumed = tmp_path / "resumed"
    shutil.copytree(rendered, resumed)
    shutil.rmtree(resumed / "objects/proc_000001")
    partial = resumed / f"objects/{writer.TMP_PREFIX}proc_000001-12345/views"
    partial.mkdir(parents=True)
    (partial / "0000.png").write_bytes(b"half a png")
    names = []

    def interrupted(tmp):
        names.append(tmp.name)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_atomic(resumed / "manifest.json", interrupted)
    (resumed / names[0]).write_text('{"complete": fa')  # the manifest write that SIGKILL cut short
    job.run(SETTINGS, SEED, resumed, workers=1, progress=False)
    _assert_same_files(resumed, rendered)


def _assert_same_files(folder: Path, expected: Path) -> None:
    got, want = all_files(folder), all_files(expected)
    assert sorted(got) == sorted(want), "other files"
    assert [name for name in want if got[name] != want[name]] == [], "files with other bytes"


def _write_mesh_folder(root: Path) -> None:
    (root / "plain").mkdir(parents=True)
    trimesh.creation.icosphere(subdivisions=1).export(root / "plain" / "ball.ply")
    cone = trimesh.creation.cone(radius=0.5, height=1.0)
    cone.visual.face_colors = [0, 255, 0, 255]
    cone.export(root / "plain" / "green_faces.ply")
    (root / "plain" / "corrupt.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 9\x00\xff")
    (root / "plain" / "empty.obj").write_text("# no faces\nv 0 0 0\nv 1 0 0\n")
    textured = root / "shapenet" / "02691156" / "abc123" / "models"
    textured.mkdir(parents=True)
    box = trimesh.creation.box()
    box = trimesh.Trimesh(box.vertices[box.faces].reshape(-1, 3), np.arange(36).reshape(-1, 3), process=False)
    red = np.zeros((8, 8, 3), np.uint8)
    red[..., 0] = 255
    from PIL import Image

    box.visual = trimesh.visual.TextureVisuals(
        uv=np.random.default_rng(0).uniform(0, 1, (36, 2)), image=Image.fromarray(red)
    )
    box.export(textured / "model_normalized.obj")
    gso = root / "gso" / "Toy" / "meshes"
    gso.mkdir(parents=True)
    trimesh.creation.cylinder(radius=0.3, height=2.0).export(gso / "model.obj")


def test_mesh_layouts_are_found(tmp_path):
    _write_mesh_folder(tmp_path)
    found = dict(meshes.find_meshes(tmp_path))
    assert sorted(found) == [
        "gso_Toy",
        "plain_ball",
        "plain_corrupt",
        "plain_empty",
        "plain_green_faces",
        "shapenet_02691156_abc123",
    ]
    assert found["shapenet_02691156_abc123"].name == "model_normalized.obj"
    normalised, centre, radius = meshes.load_mesh(found["gso_Toy"])
    vertices = np.concatenate([m.vertices for m in normalised])
    np.testing.assert_allclose(np.linalg.norm(vertices, axis=-1).max(), 1.0, rtol=1e-6)
    assert radius == pytest.approx(np.hypot(0.3, 1.0), rel=1e-3)


def test_bad_meshes_are_skipped_and_recorded(tmp_path):
    _write_mesh_folder(tmp_path / "meshes")
    code = main(
        [
            "render",
            "--out",
            str(tmp_path / "out"),
            "--meshes",
            str(tmp_path / "meshes"),
            "--views",
            "3",
            "--size",
            "32",
            "--no-progress",
            "--split-fractions",
            "0",
            "0",
            "1",
        ]
    )
    assert code == 0
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert [o["name"] for o in manifest["objects"]] == [
        "gso_Toy",
        "plain_ball",
        "plain_green_faces",
        "shapenet_02691156_abc123",
    ]
    assert {o["split"] for o in manifest["objects"]} == {"test"}
    failed = {f["name"]: f["error"] for f in manifest["failed"]}
    assert sorted(failed) == ["plain_corrupt", "plain_empty"] and all(failed.values())
    textured = open_renders(tmp_path / "out").load("shapenet_02691156_abc123")
    pixels = textured.images[textured.masks].astype(int)
    assert np.mean(pixels[:, 0] > pixels[:, 1] + 30) > 0.9  # the red texture made it through
    green = open_renders(tmp_path / "out").load("plain_green_faces")
    pixels = green.images[green.masks].astype(int)
    assert np.mean(pixels[:, 1] > pixels[:, 0] + 30) > 0.9  # and the face colours


@pytest.mark.parametrize(
    "args, message",
    [
        (["--procedural", "2", "--elevation", "50", "10"], "--elevation"),
        (["--procedural", "2", "--split-fractions", "0.5", "0.5", "0.5"], "--split-fractions"),
        (["--procedural", "0"], "exactly one"),
        (["--procedural", "2", "--distance", "1.05"], "--distance"),
        (["--procedural", "2", "--sphere-fraction", "1.5"], "--sphere-fraction"),
        (["--procedural", "2", "--texture-photos", "/nonexistent"], "--texture-photos"),
    ],
)
def test_bad_options_are_reported(tmp_path, args, message):
    with pytest.raises(ValueError, match=message):
        job.run(_settings_from(args), 0, tmp_path, progress=False)


def _settings_from(args: list[str]) -> job.Settings:
    return settings_from_args(parser().parse_args(["render", "--out", "x", *args]))


@pytest.mark.parametrize("option", ["--builtin-backgrounds", "--backgrounds"])
def test_composited_copies(tmp_path, option):
    args = [option]
    if option == "--backgrounds":
        (tmp_path / "bg").mkdir()
        cv2.imwrite(str(tmp_path / "bg" / "white.png"), np.full((50, 70, 3), 255, np.uint8))
        args.append(str(tmp_path / "bg"))
    assert (
        main(
            [
                "render",
                "--out",
                str(tmp_path / "out"),
                "--procedural",
                "1",
                "--views",
                "3",
                "--size",
                "32",
                "--no-progress",
                *args,
            ]
        )
        == 0
    )
    ds = open_renders(tmp_path / "out")
    plain, composited = ds.load("proc_000000"), ds.load("proc_000000", composited=True)
    np.testing.assert_array_equal(plain.masks, composited.masks)
    alpha = cv2.imread(str(tmp_path / "out/objects/proc_000000/views/0000.png"), cv2.IMREAD_UNCHANGED)[..., 3]
    np.testing.assert_array_equal(composited.images[0][alpha == 255], plain.images[0][alpha == 255])
    background = composited.images[0][alpha == 0]
    assert background.mean() > 20  # no longer black
    if option == "--backgrounds":
        assert np.all(background == 255)


def test_sample_views_geometry():
    R, t = cameras.sample_views(np.random.default_rng(0), 4000, elevation_deg=(-90, 90), roll_deg=30, distance=3.0)
    check_rotations(R)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    np.testing.assert_allclose(t[:, :2], 0.0, atol=1e-9)  # the object's centre is on the optical axis
    assert np.all((t[:, 2] >= 2.7 - 1e-9) & (t[:, 2] <= 3.3 + 1e-9))
    centres = -np.einsum("vji,vj->vi", R, t)
    heights = centres[:, 2] / np.linalg.norm(centres, axis=-1)
    assert abs(np.mean(heights > 0.5) - 0.25) < 0.03  # uniform on the sphere's area: z uniform
    roll = np.degrees(np.arctan2(-R[:, 0, 2], -R[:, 1, 2]))  # image angle of the object's up axis
    assert np.abs(roll).max() <= 30 + 1e-6 and np.abs(roll).max() > 25
    pose = cameras.gl_camera_pose(R[0], t[0])  # pyrender: camera looks down its -z axis, y up
    np.testing.assert_allclose(pose[:3, 3], centres[0], atol=1e-9)
    np.testing.assert_allclose(-pose[:3, 2], -centres[0] / np.linalg.norm(centres[0]), atol=1e-9)
    np.testing.assert_allclose(pose[:3, 1], -R[0, 1], atol=1e-9)


# Made with the version-1 code before version 2 existed (commit a43e707): v1 must keep these bytes.
V1_SETTINGS = job.Settings(procedural=3, views=4, size=32, procedural_version=1)
V1_OBJECTS_SHA256 = "111b1058e769ec903daecf7b9b8b58167f1961a3f466d8f4adadaa84d41a35c5"
V1_GEOMETRY_SHA256 = "d1ff36ea1d7abf468d1702d06ddfa1e177c99c58d4e3fa78228cc217b7751de2"


def test_version_1_output_unchanged(tmp_path):
    geometry = hashlib.sha256()
    for i in range(5):
        for part in procedural.make_object(np.random.default_rng([7, i])):
            for array in (part.positions, part.normals, part.uvs, part.texture):
                geometry.update(np.ascontiguousarray(array).tobytes())
            geometry.update(repr(part.roughness).encode())
    assert geometry.hexdigest() == V1_GEOMETRY_SHA256
    manifest = job.run(V1_SETTINGS, 7, tmp_path, progress=False)
    assert manifest["settings"]["procedural_version"] == 1
    rendered = hashlib.sha256()
    for name, data in all_files(tmp_path / "objects").items():
        rendered.update(f"objects/{name}".encode())
        rendered.update(data)
    assert rendered.hexdigest() == V1_OBJECTS_SHA256  # pixels too: a different GL stack would change them


def _assert_normalised_parts(parts) -> None:
    """Centred on the bounding box, farthest vertex at 1, every part a valid textured material."""
    points = np.concatenate([p.positions for p in parts])
    np.testing.assert_allclose(np.linalg.norm(points, axis=-1).max(), 1.0, rtol=1e-5)
    np.testing.assert_allclose((points.min(0) + points.max(0)) / 2, 0.0, atol=1e-5)
    for p in parts:
        chex.assert_shape(p.texture, (procedural.TEXTURE_SIZE, procedural.TEXTURE_SIZE, 3))
        assert np.all(np.isfinite(p.normals)) and 0 <= p.metallic <= 1


def test_version_2_objects():
    photos = [np.random.default_rng(0).integers(0, 256, (90, 120, 3), dtype=np.uint8)]
    counts, plain, parts_seen = [], 0, 0
    for i in range(60):
        parts = procedural_v2.make_object(np.random.default_rng([0, i]), photos)
        _assert_normalised_parts(parts)
        counts.append(len(parts))
        plain += sum(bool(np.all(p.texture == p.texture[0, 0])) for p in parts)
        parts_seen += len(parts)
    assert min(counts) >= 1 and max(counts) <= 6 and len(set(counts)) >= 4
    assert plain / parts_seen >= 0.4  # the model must read shape, not only paint


def test_version_3_objects():
    photos = [np.random.default_rng(0).integers(0, 256, (90, 120, 3), dtype=np.uint8)]
    counts, thin_parts = [], 0
    for i in range(60):
        parts = procedural_v3.make_object(np.random.default_rng([0, i]), photos)
        _assert_normalised_parts(parts)
        for p in parts:
            extent = p.positions.max(0) - p.positions.min(0)
            thin_parts += bool(np.sort(extent)[1] < 0.2 * extent.max())  # a rod or pin: long and narrow
        counts.append(len(parts))
    assert min(counts) >= 2 and max(counts) <= 6 and len(set(counts)) >= 4
    assert thin_parts >= 30  # thin features are what the generator is for
    first, again = (procedural_v3.make_object(np.random.default_rng([0, 3]), photos) for _ in range(2))
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a.positions, b.positions)
        np.testing.assert_array_equal(a.texture, b.texture)


def test_version_3_parts_stand_square_on_a_face():
    base = trimesh.creation.box(extents=[0.8, 0.5, 0.3])
    for i in range(40):
        mesh, transform, _ = procedural_v3._attachment(np.random.default_rng(i), base, round_sides=False)
        rotation = transform[:3, :3]
        np.testing.assert_allclose(np.abs(rotation).sum(0), 1.0, atol=1e-12)  # a signed permutation: right angles
        placed = mesh.copy()
        placed.apply_transform(transform)
        (lo, hi), (base_lo, base_hi) = placed.bounds, base.bounds
        assert np.all(lo < base_hi) and np.all(hi > base_lo)  # it reaches into the base: attached, not floating
        assert np.any(hi > base_hi + 1e-3) or np.any(lo < base_lo - 1e-3)  # and stands out of it


def test_version_3_renders_and_is_recorded(tmp_path):
    manifest = job.run(job.Settings(procedural=2, views=3, size=32, procedural_version=3), 5, tmp_path, progress=False)
    assert manifest["settings"]["procedural_version"] == 3 and not manifest["failed"]
    views = open_renders(tmp_path).load("proc_000001")
    assert views.masks.any(axis=(1, 2)).all()
    with pytest.raises(ValueError, match="--procedural-version must be 1, 2 or 3"):
        job.Settings(procedural=2, procedural_version=4).validate()


def _elevation_and_roll(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Degrees (V,) of camera elevation above the object's xy plane and image roll of its z axis."""
    centres = -np.einsum("vji,vj->vi", R, t)
    elevation = np.degrees(np.arcsin(centres[:, 2] / np.linalg.norm(centres, axis=-1)))
    return elevation, np.degrees(np.arctan2(-R[:, 0, 2], -R[:, 1, 2]))


def test_sphere_fraction_mixes_view_modes(tmp_path):
    settings = job.Settings(procedural=6, views=10, size=32, sphere_fraction=0.5, sphere_roll=30)
    manifest = job.run(settings, 1, tmp_path, progress=False)
    modes = {o["name"]: o["views"] for o in manifest["objects"]}
    assert set(modes.values()) == {"sphere", "tabletop"}
    ds = open_renders(tmp_path)
    for name, mode in modes.items():
        cams = ds.cameras(name)
        elevation, roll = _elevation_and_roll(cams["R"], cams["t"])
        if mode == "sphere":
            assert elevation.min() < -10 and np.abs(roll).max() > 1 and np.abs(roll).max() <= 30 + 1e-6
        else:
            assert elevation.min() >= -10 - 1e-6 and elevation.max() <= 80 + 1e-6
            np.testing.assert_allclose(roll, 0.0, atol=1e-6)
    again = job.run(settings, 1, tmp_path / "again", progress=False)  # the modes follow the seed
    assert {o["name"]: o["views"] for o in again["objects"]} == modes
