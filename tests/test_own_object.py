"""End to end, through the CLIs: onboard a mug from its mesh or from COLMAP-posed photos with the
shipped model, predict held-back photos of it, check the JSON lines and the errors."""

import importlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from effgrot_jax import conventions, onboard, predict, predictor, rotations, symmetry
from effgrot_jax.datasets import posed

pytest.importorskip("pyrender")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "experiments"))
own_object = importlib.import_module("own_object")


@pytest.fixture(scope="module")
def mug(tmp_path_factory):
    return own_object.write_mug(tmp_path_factory.mktemp("mesh") / "mug.ply")


def _predict_errors(object_dir, photos_dir, R_true, tmp_path, convention="opencv"):
    out = tmp_path / f"poses_{convention}.jsonl"
    # predict flags at the object's own threshold, which configure sets without losing the object.
    predictor.main(["configure", str(object_dir), str(object_dir), "--flag-threshold", "50"])
    predict.main(
        [
            "--object",
            str(object_dir),
            "--image",
            str(photos_dir / "images"),
            "--masks",
            str(photos_dir / "masks"),
            "--out",
            str(out),
            "--convention",
            convention,
            "--batch",
            "4",
        ]
    )
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert [line["image"].rsplit("/", 1)[1] for line in lines] == [f"{v:03d}.png" for v in range(len(R_true))]
    threshold = onboard.load_object(object_dir).predictor.flag_threshold
    assert threshold == 50.0
    for line in lines:
        assert line["convention"] == convention and line["time_ms"] > 0
        assert {"score", "value", "threshold", "trusted"} <= set(line["confidence"])
        assert line["confidence"]["threshold"] == threshold
        assert line["confidence"]["trusted"] == (line["confidence"]["value"] <= threshold)
        np.testing.assert_allclose(conventions.quaternion_to_matrix(line["quaternion"]), line["R"], atol=1e-4)
    R = conventions.to_opencv(np.array([line["R"] for line in lines]), convention)
    return np.degrees(np.diag(rotations.pairwise_angles_np(R, R_true)))


@pytest.mark.usefixtures("real_taef2")
def test_onboard_from_mesh_then_predict_held_back_views(mug, tmp_path):
    object_dir = onboard.main(
        # no adaptation: its own test is below, and 200 steps would cost CI a minute
        [
            "--mesh",
            str(mug),
            "--out",
            str(tmp_path / "mug"),
            "--refs",
            "48",
            "--elevation",
            "0",
            "60",
            "--adapt-steps",
            "0",
        ]
    )
    loaded = onboard.load_object(object_dir)
    assert loaded.onboarded.num_references == 48 and loaded.crops.shape == (48, 64, 64, 3)
    assert loaded.info["convention"] == "opencv" and loaded.info["source"]["mesh"].endswith("mug.ply")
    R_true, _, _ = own_object.write_photos(mug, tmp_path / "held_back", 6, seed=123)
    errors = _predict_errors(object_dir, tmp_path / "held_back", R_true, tmp_path)
    assert np.median(errors) < 20.0, errors
    # The same predictions written in another convention convert back to the same rotations.
    np.testing.assert_allclose(
        _predict_errors(object_dir, tmp_path / "held_back", R_true, tmp_path, "blender"), errors, atol=1e-2
    )


@pytest.mark.usefixtures("real_taef2")
def test_onboard_from_colmap_model_then_predict(mug, tmp_path):
    R, t, K = own_object.write_photos(mug, tmp_path / "project", 40, seed=7)
    model = tmp_path / "project" / "sparse" / "0"
    model.mkdir(parents=True)
    (model / "cameras.txt").write_text(
        f"# CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]\n1 PINHOLE {own_object.RENDER_SIZE} {own_object.RENDER_SIZE} "
        f"{K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}\n"
    )
    lines = ["# IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME"]
    for v, q in enumerate(conventions.matrix_to_quaternion(R)):
        lines += [f"{v + 1} {' '.join(map(str, q))} {' '.join(map(str, t[v]))} 1 {v:03d}.png", ""]
    (model / "images.txt").write_text("\n".join(lines) + "\n")
    object_dir = onboard.main(
        [
            "--photos",
            str(model),
            "--masks",
            str(tmp_path / "project" / "masks"),
            "--out",
            str(tmp_path / "mug_colmap"),
            "--refs",
            "32",
            "--adapt-steps",
            "0",  # reading COLMAP, not adaptation
        ]
    )
    assert onboard.load_object(object_dir).info["source"]["format"] == "colmap"
    R_true, _, _ = own_object.write_photos(mug, tmp_path / "held_back", 6, seed=321)
    errors = _predict_errors(object_dir, tmp_path / "held_back", R_true, tmp_path)
    assert np.median(errors) < 25.0, errors


def test_photos_on_backgrounds_keep_the_object_and_give_its_box_in_place_of_its_mask(mug, tmp_path):
    R, _, _ = own_object.write_photos(mug, tmp_path, 3, seed=5)
    boxed = posed.read_table(own_object.write_photos_on_backgrounds(tmp_path, seed=0))
    masked = posed.read_table(tmp_path / "poses.json")
    assert [photo.mask for photo in boxed] == [None] * 3
    size = own_object.RENDER_SIZE
    for v, (photo, original) in enumerate(zip(boxed, masked, strict=True)):
        mask = posed.read_mask(original.mask, original.source)
        rgb, on_photo = (posed.read_rgb(p.image, p.source) for p in (original, photo))
        np.testing.assert_array_equal(on_photo[mask], rgb[mask])
        assert rgb[~mask].mean() < 1 and on_photo[~mask].mean() > 10  # black behind it before, a photo now
        # the crop is cut where the mask would have put it
        assert posed.object_box(photo, size, size, None) == posed.object_box(original, size, size, mask)
        np.testing.assert_allclose(photo.rotation, R[v], atol=1e-6)


def test_predict_refuses_a_missing_image_before_any_work(tmp_path, capsys):
    with pytest.raises(SystemExit, match="no such image"):
        predict.main(["--object", str(tmp_path), "--image", str(tmp_path / "nope.png")])


@pytest.mark.usefixtures("real_taef2")
def test_onboard_with_adaptation_keeps_the_adapted_net_through_configure(mug, tmp_path):
    with pytest.raises(SystemExit, match="steps"):
        onboard.main(["--mesh", str(mug), "--out", str(tmp_path / "bad"), "--adapt-steps", "-1"])
    assert not (tmp_path / "bad").exists()
    with pytest.raises(SystemExit, match="which a `--mesh` gives"):
        onboard.main(["--photos", str(tmp_path), "--out", str(tmp_path / "bad"), "--segmenter-adapt-steps", "2"])
    with pytest.raises(SystemExit, match="adapt-query-views.*which a `--mesh` gives"):
        onboard.main(["--photos", str(tmp_path), "--out", str(tmp_path / "bad"), "--adapt-query-views", "2"])
    args = ["--mesh", str(mug), "--out", str(tmp_path / "mug"), "--refs", "12", "--adapt-steps", "2"]
    object_dir = onboard.main([*args, "--segmenter-adapt-steps", "2", "--adapt-query-views", "2"])
    loaded = onboard.load_object(object_dir)
    assert loaded.predictor.adapt_steps == 2 and loaded.onboarded.params is not None
    assert loaded.predictor.adapt_query_views == 2
    shipped_model = predictor.load(onboard.DEFAULT_MODEL)
    shipped = shipped_model.variables["params"]
    assert not np.allclose(loaded.onboarded.params["head_fc2"]["kernel"], shipped["head_fc2"]["kernel"])
    assert loaded.onboarded.segmenter is not None and loaded.predictor.segmenter_adapt_steps == 2
    kernel = lambda variables: np.asarray(variables["params"]["Conv_0"]["kernel"])  # noqa: E731
    assert not np.allclose(kernel(loaded.onboarded.segmenter), kernel(shipped_model.segmenter.variables))
    predictor.main(["configure", str(object_dir), str(object_dir), "--flag-threshold", "50"])
    again = onboard.load_object(object_dir)
    assert again.predictor.adapt_query_views == 2
    for key in ("head_fc2", "latent_proj"):
        np.testing.assert_array_equal(again.onboarded.params[key]["kernel"], loaded.onboarded.params[key]["kernel"])
    np.testing.assert_array_equal(kernel(again.onboarded.segmenter), kernel(loaded.onboarded.segmenter))


def test_mesh_extra_views_are_other_renders_over_the_same_elevations(mug):
    crops, R, masks = onboard.mesh_extra_views(mug, 32, 6, elevation=(10.0, 40.0), seed=3)
    assert crops.shape == (6, 32, 32, 3) and crops.dtype == np.uint8 and masks.shape == (6, 32, 32)
    assert masks.any((1, 2)).all() and crops[~masks].mean() < 0.1 * crops[masks].mean()  # on black, edges antialiased
    rotations.check_rotations(R, "R")
    elevation = np.degrees(np.arcsin(-R[:, 2, 2]))  # the camera's forward axis against the mesh's z (up)
    assert (elevation > 9.0).all() and (elevation < 41.0).all(), elevation
    refs_R = onboard.mesh_references(mug, 32, 6, elevation=(10.0, 40.0), seed=3)[1]
    assert np.degrees(rotations.pairwise_angles_np(R, refs_R)).min() > 0.1  # not the references again
    np.testing.assert_array_equal(onboard.mesh_extra_views(mug, 32, 6, elevation=(10.0, 40.0), seed=3)[0], crops)


@pytest.mark.usefixtures("real_taef2")
def test_onboard_adapts_on_extra_renders_and_says_so(mug, tmp_path, monkeypatch):
    with pytest.raises(SystemExit, match="adapt-renders.*renders more views of a `--mesh`"):
        onboard.main(["--photos", str(tmp_path), "--out", str(tmp_path / "bad"), "--adapt-renders", "4"])
    with pytest.raises(SystemExit, match="adaptation is off"):
        onboard.main(["--mesh", str(mug), "--out", str(tmp_path / "bad"), "--adapt-renders", "4", "--adapt-steps", "0"])
    with pytest.raises(SystemExit, match="give one"):
        onboard.main(
            ["--mesh", str(mug), "--out", str(tmp_path / "bad"), "--adapt-renders", "4", "--adapt-query-views", "2"]
        )
    assert not (tmp_path / "bad").exists()
    args = ["--mesh", str(mug), "--refs", "6", "--adapt-steps", "2"]
    unsegmented = [*args, "--segmenter-adapt-steps", "0"]
    plain = onboard.load_object(onboard.main([*unsegmented, "--out", str(tmp_path / "plain"), "--adapt-renders", "0"]))
    extra = onboard.load_object(onboard.main([*unsegmented, "--out", str(tmp_path / "extra"), "--adapt-renders", "5"]))
    assert extra.onboarded.segmenter is None and extra.predictor.segmenter_adapt_steps == 0
    assert extra.info["source"]["adapt_renders"] == 5 and "adapt_renders" not in plain.info["source"]
    # The estimate is chosen on held-out renders only where references are dense enough for it to differ from
    # the regression; 6 are not, so the model's own stands.
    assert extra.onboarded.estimate is None and extra.info["estimate"] == "checked_regression"
    assert plain.onboarded.estimate is None and plain.info["estimate"] == "checked_regression"
    # Where the net adapts, the default renders more views and adapts the segmenter on them first.
    monkeypatch.setattr(onboard, "DEFAULT_ADAPT_RENDERS", 3)
    monkeypatch.setattr(onboard, "DEFAULT_SEGMENTER_ADAPT_STEPS", 2)
    default = onboard.load_object(onboard.main([*args, "--out", str(tmp_path / "default")]))
    assert default.info["source"]["adapt_renders"] == 3
    assert default.predictor.segmenter_adapt_steps == 2 and default.onboarded.segmenter is not None
    assert default.predictor.query_mask_choices == onboard.DEFAULT_QUERY_MASK_CHOICES  # where the segmenter adapts
    assert extra.predictor.query_mask_choices == ()
    unchosen = [*args, "--out", str(tmp_path / "unchosen"), "--adapt-renders", "0", "--query-mask-choices"]
    assert onboard.load_object(onboard.main(unchosen)).predictor.query_mask_choices == ()
    unadapted = onboard.load_object(onboard.main([*args[:-1], "0", "--out", str(tmp_path / "unadapted")]))
    assert "adapt_renders" not in unadapted.info["source"]
    assert unadapted.predictor.segmenter_adapt_steps == 0 and unadapted.onboarded.segmenter is None
    assert unadapted.predictor.query_mask_choices == ()
    kernel = lambda obj: np.asarray(obj.onboarded.params["head_fc2"]["kernel"])  # noqa: E731
    assert not np.allclose(kernel(extra), kernel(plain))
    np.testing.assert_array_equal(extra.onboarded.rotations, plain.onboarded.rotations)  # the same references


@pytest.mark.usefixtures("real_taef2")
def test_onboard_a_symmetric_object_labels_its_references_by_their_canonical_equivalents(mug, tmp_path):
    about_z = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    (tmp_path / "sym.json").write_text(json.dumps(about_z))
    with pytest.raises(SystemExit, match="give `--mesh`"):
        onboard.main(["--photos", str(tmp_path), "--out", str(tmp_path / "bad"), "--find-symmetries"])
    (tmp_path / "none.json").write_text("{}")
    with pytest.raises(SystemExit, match="neither"):
        onboard.main(["--mesh", str(mug), "--out", str(tmp_path / "bad"), "--symmetries", str(tmp_path / "none.json")])
    args = ["--mesh", str(mug), "--refs", "8", "--adapt-steps", "0"]  # labels, not adaptation
    object_dir = onboard.main([*args, "--out", str(tmp_path / "mug"), "--symmetries", str(tmp_path / "sym.json")])
    loaded = onboard.load_object(object_dir)
    assert loaded.info["symmetries"] == about_z
    model = predictor.load(onboard.DEFAULT_MODEL)
    _, R, _ = onboard.mesh_references(mug, model.crop_size, 8)
    canonical = symmetry.canonical_rotations(R, symmetry.symmetry_rotations(about_z))
    np.testing.assert_allclose(loaded.onboarded.rotations, canonical, atol=1e-5)
    # The mug's handle breaks the symmetry its body has: nothing is found, the labels are as rendered.
    found = onboard.load_object(onboard.main([*args, "--out", str(tmp_path / "found"), "--find-symmetries"]))
    assert "symmetries" not in found.info
    np.testing.assert_allclose(found.onboarded.rotations, R, atol=1e-6)
