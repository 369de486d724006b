"""data_gen symmetries: rendered symmetry checks into models_info.json, read back by the renders reader."""

from __future__ import annotations

import os

import numpy as np
import pytest
import trimesh

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from data_gen import job, symmetries  # noqa: E402
from data_gen.__main__ import main  # noqa: E402
from effgrot_jax.datasets.renders import open_renders  # noqa: E402


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    meshes = tmp_path_factory.mktemp("meshes")
    trimesh.creation.box(extents=(1.0, 0.6, 0.3)).export(meshes / "brick.ply")
    trimesh.creation.cone(radius=0.5, height=1.0, sections=48).export(meshes / "cone.ply")
    bump = trimesh.creation.icosphere(subdivisions=2, radius=0.2)
    bump.apply_translation((0.45, 0.25, 0.15))
    trimesh.util.concatenate([trimesh.creation.box(extents=(1.0, 0.6, 0.3)), bump]).export(meshes / "bumped.ply")
    out = tmp_path_factory.mktemp("renders")
    job.run(job.Settings(meshes=str(meshes), views=2, size=32, split_fractions=(0, 0, 1)), 0, out, progress=False)
    assert main(["symmetries", "--data", str(out), "--views", "8", "--no-progress"]) == 0
    return out


def test_finds_the_half_turns_of_a_brick_and_the_axis_of_a_cone(rendered):
    dataset = open_renders(rendered)
    brick = dataset.load("brick").symmetries
    assert brick.shape == (4, 3, 3)  # the identity and the half turns about x, y and z
    np.testing.assert_allclose(
        sorted(np.round(np.diagonal(brick, axis1=1, axis2=2)).tolist()),
        sorted([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]),
        atol=1e-6,
    )
    info = dataset.models_info["cone"]
    assert info["symmetries_discrete"] == [] and len(info["symmetries_continuous"]) == 1
    np.testing.assert_allclose(np.abs(info["symmetries_continuous"][0]["axis"]), [0, 0, 1], atol=1e-6)
    assert dataset.load("cone").symmetries.shape == (360, 3, 3)


def test_a_bump_breaks_the_symmetries(rendered):
    assert open_renders(rendered).load("bumped").symmetries is None
    scores = open_renders(rendered).models_info["bumped"]["symmetry_check"]["score_over_threshold"]
    assert min(scores.values()) > 1.0


def test_a_rerun_keeps_the_file_and_other_settings_recompute(rendered):
    path = rendered / "models_info.json"
    before = path.read_bytes()
    symmetries.write_models_info(rendered, views=8, progress=False)
    assert path.read_bytes() == before
    symmetries.write_models_info(rendered, views=6, progress=False)
    assert {e["symmetry_check"]["views"] for e in open_renders(rendered).models_info.values()} == {6}


def test_procedural_folders_regenerate_their_objects(tmp_path):
    settings = job.Settings(procedural=1, views=2, size=16, split_fractions=(0, 0, 1))
    job.run(settings, 4, tmp_path, progress=False)
    info = open_renders(symmetries.write_models_info(tmp_path, views=4, progress=False).parent).models_info
    assert list(info) == ["proc_000000"] and info["proc_000000"]["symmetry_check"]["views"] == 4


@pytest.mark.parametrize("kwargs, message", [({"views": 0}, "--views"), ({"tolerance_deg": 0.0}, "--tolerance-deg")])
def test_bad_options_are_reported(tmp_path, kwargs, message):
    with pytest.raises(ValueError, match=message):
        symmetries.write_models_info(tmp_path, **kwargs)
    with pytest.raises(ValueError, match="manifest.json"):
        symmetries.write_models_info(tmp_path)
