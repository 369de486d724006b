import json

import chex
import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import _random_rotations_np, render_blobs

from effgrot_jax import datasets, encoders, evaluate, inplane, model, predictor, protocol, rotations
from effgrot_jax.configs import tiny
from effgrot_jax.datasets.types import EvalObject, ObjectViews
from effgrot_jax.validation import parse_counts


def _blob_object(name: str, num_views: int, size: int = 32, seed: int = 0) -> ObjectViews:
    rng = np.random.default_rng(seed)
    points, colours, radii = rng.uniform(-1, 1, (5, 3)), rng.integers(40, 256, (5, 3)), rng.uniform(0.05, 0.12, 5)
    R = _random_rotations_np(rng, num_views).astype(np.float32)
    rgba = np.stack([render_blobs(points, colours, radii, r, size) for r in R])
    return ObjectViews(name=name, images=rgba[..., :3], rotations=R, masks=rgba[..., 3] > 0)


def _pool_encoder(fingerprint: str = "pool-8", channels: int = 3) -> encoders.Encoder:
    """A fast stand-in encoder: 8x8 average pooling, (B, S, S, 3) -> (B, S/8, S/8, channels)."""

    def apply(params, images):
        b, h, w, c = images.shape
        pooled = images.reshape(b, h // 8, 8, w // 8, 8, c).mean(axis=(2, 4)) * params["scale"]
        return jnp.concatenate([pooled] * (channels // 3) + [pooled[..., : channels % 3]], axis=-1)

    return encoders.Encoder("pool", {"scale": np.float32(1.0)}, jax.jit(apply), channels, fingerprint)


@pytest.fixture(scope="module")
def tiny_setup():
    config = tiny.get_config()
    encoder = _pool_encoder()
    net = model.net_from_config(config.model)
    variables = model.init_variables(net, jax.random.key(0), (4, 4, encoder.latent_channels))
    trained = predictor.Predictor(net, variables, encoder, config.data.crop_size, config, step=0)
    objects = [_blob_object(f"obj{i}", 20, seed=i) for i in range(2)]
    return trained, encoder, objects


def test_metrics_on_constructed_errors():
    m = protocol.metrics([1.0, 4.9, 5.0, 9.0, 14.0, 30.0])
    assert m["acc5"] == pytest.approx(100 * 2 / 6)
    assert m["acc10"] == pytest.approx(100 * 4 / 6)
    assert m["acc15"] == pytest.approx(100 * 5 / 6)
    assert m["mean_err"] == pytest.approx(63.9 / 6)
    assert m["median_err"] == pytest.approx(7.0)
    avg = protocol.average_metrics([m, {k: 0.0 for k in protocol.METRICS}])
    assert avg["acc15"] == pytest.approx(50 * 5 / 6)
    with pytest.raises(ValueError, match="errors_deg"):
        protocol.metrics([])


def test_split_references_is_fps_and_the_rest_are_queries():
    R = np.asarray(rotations.random_rotations(jax.random.key(5), (30,)))
    ref_idx, query_idx = protocol.split_references(R, 6)
    np.testing.assert_array_equal(ref_idx, rotations.farthest_point_sampling(R, 6, start=0))
    assert ref_idx[0] == 0
    assert set(ref_idx).isdisjoint(query_idx) and len(ref_idx) + len(query_idx) == 30
    np.testing.assert_array_equal(query_idx, np.sort(query_idx))
    np.testing.assert_array_equal(protocol.split_references(R, 6)[0], ref_idx)  # deterministic


def _project(R, point, size, focal=40.0, depth=4.0):
    centre = (size - 1) / 2.0
    x = R @ point + np.array([0.0, 0.0, depth])
    return np.array([focal * x[0] / x[2] + centre, focal * x[1] / x[2] + centre])


@pytest.mark.parametrize("angle", [-40.0, 25.0, 90.0])
def test_inplane_rotation_of_image_and_rotation_agree(angle):
    """A dot drawn at a 3D point's projection lands, after the image roll, where the rolled R projects it."""
    size, point = 64, np.array([1.6, -1.2, 0.3])
    R = np.asarray(rotations.random_rotations(jax.random.key(7), ()), np.float64)
    u, v = _project(R, point, size)
    yy, xx = np.mgrid[:size, :size]
    blob = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 1.5**2))
    image = np.repeat((255 * blob).astype(np.uint8)[..., None], 3, axis=-1)[None]
    rolled_image, rolled_R = inplane.rotate_inplane(image, R[None].astype(np.float32), angle)
    weight = rolled_image[0, ..., 0].astype(np.float64)
    found = np.array([(weight * xx).sum(), (weight * yy).sum()]) / weight.sum()
    expected = _project(rolled_R[0].astype(np.float64), point, size)
    assert np.linalg.norm(found - expected) < 0.5, (found, expected, (u, v))
    assert np.linalg.norm(expected - (u, v)) > 5  # the dot really moved


def test_augment_inplane_stacks_every_angle():
    obj = _blob_object("a", 3)
    images, R = inplane.augment_inplane(obj.images, obj.rotations)
    chex.assert_shape(images, (15, 32, 32, 3))
    chex.assert_shape(R, (15, 3, 3))
    zero = inplane.INPLANE_ANGLES_DEG.index(0.0)
    np.testing.assert_array_equal(images[3 * zero : 3 * zero + 3], obj.images)
    np.testing.assert_allclose(R[3 * zero : 3 * zero + 3], obj.rotations, atol=1e-6)


def test_evaluate_objects_schema_and_values(tiny_setup):
    trained, encoder, objects = tiny_setup
    results = protocol.evaluate_objects(trained, objects, [4, 8])
    assert results["objects"] == 2 and results["encoder"] == "pool"
    assert set(results["refs"]) == {"4", "8"}
    for k, entry in results["refs"].items():
        assert set(entry) == {"model", "oracle", "latent_nn", "symmetry_aware", "per_object"}
        assert not entry["per_object"]["obj0"]["symmetric"]
        assert entry["symmetry_aware"]["model"] == entry["model"]  # no symmetric object: the plain errors
        assert set(entry["per_object"]) == {"obj0", "obj1"}
        for method in protocol.METHODS:
            assert set(entry[method]) == set(protocol.METRICS)
            per = [entry["per_object"][n][method]["acc15"] for n in ("obj0", "obj1")]
            assert entry[method]["acc15"] == pytest.approx(np.mean(per))
        assert entry["per_object"]["obj0"]["queries"] == 20 - int(k)
    # More references can only bring the nearest one closer.
    assert results["refs"]["8"]["oracle"]["mean_err"] <= results["refs"]["4"]["oracle"]["mean_err"]
    json.dumps(results)  # JSON-able
    print(protocol.format_table(results))


def test_per_query_errors_match_oracle_definition(tiny_setup):
    trained, encoder, objects = tiny_setup
    seen = []
    errors = protocol.per_query_errors(trained, objects[:1], [4], on_predictions=lambda *call: seen.append(call))
    ((name, k, predictions),) = seen  # once per object and K, with what the errors were computed from
    assert (name, k) == ("obj0", 4)
    shown = protocol.angular_errors_deg(predictions["model"], predictions["query_rotations"])
    np.testing.assert_allclose(shown, errors[4]["obj0"]["model"], atol=1e-4)
    assert predictions["onboarded"].latents.shape[0] == len(predictions["ref_rotations"])
    obj = objects[0]
    ref_idx, query_idx = protocol.split_references(obj.rotations, 4)
    best = np.rad2deg(rotations.pairwise_angles_np(obj.rotations[query_idx], obj.rotations[ref_idx]).min(axis=1))
    np.testing.assert_allclose(errors[4]["obj0"]["oracle"], best, atol=0.05)
    assert errors[4]["obj0"]["model"].shape == (16,)


def test_twin_predictions_predict_other_queries_with_the_same_onboarding(tiny_setup):
    """An object with other query crops (and the same references) is predicted from the first one's
    onboarding as it would be onboarding it afresh."""
    trained, encoder, objects = tiny_setup
    obj = objects[0]
    twin = obj._replace(query_images=np.ascontiguousarray(obj.images[:, ::-1]))  # other crops, same references
    first = protocol.object_predictions(trained, obj, 4)
    from_first = protocol.twin_predictions(trained, first, twin, 4)
    afresh = protocol.object_predictions(trained, twin, 4)
    for key in ("model", "oracle", "latent_nn", "query_rotations", "ref_rotations"):
        np.testing.assert_allclose(from_first[key], afresh[key], atol=1e-5)
    assert not np.allclose(from_first["model"], first["model"], atol=1e-3)  # its own queries, not the first's
    with pytest.raises(ValueError, match="other references than 'obj0'.s 8"):
        protocol.twin_predictions(trained, first, twin, 8)
    errors = protocol.query_errors(trained, from_first, twin)
    np.testing.assert_allclose(
        errors["model"], protocol.per_query_errors(trained, [twin], [4])[4]["obj0"]["model"], atol=1e-4
    )


def test_a_net_with_a_retrieval_head_adds_the_retrieval_method(tiny_setup):
    trained, encoder, objects = tiny_setup
    net = trained.net.clone(retrieval_dim=8)
    variables = model.init_variables(net, jax.random.key(0), (4, 4, encoder.latent_channels))
    with_head = predictor.Predictor(net, variables, encoder, trained.crop_size)
    assert protocol.methods_of(with_head) == (*protocol.METHODS, protocol.RETRIEVAL)
    obj = objects[0]
    errors = protocol.per_query_errors(with_head, [obj], [4])[4]["obj0"]
    ref_idx, query_idx = protocol.split_references(obj.rotations, 4)
    onboarded = with_head.onboard(obj.images[ref_idx], obj.rotations[ref_idx])
    _, scores = with_head.predict(onboarded, obj.images[query_idx], return_scores=True)
    picked = obj.rotations[ref_idx][scores.argmax(-1)]
    expected = np.rad2deg(rotations.pairwise_angles_np(obj.rotations[query_idx], picked).diagonal())
    np.testing.assert_allclose(errors["retrieval"], expected, atol=0.05)
    assert np.all(errors["retrieval"] >= errors["oracle"] - 0.05)
    results = protocol.evaluate_objects(with_head, objects, [4])
    assert set(results["refs"]["4"]) == {*protocol.METHODS, protocol.RETRIEVAL, "symmetry_aware", "per_object"}
    assert "retrieval" in protocol.format_table(results)


def test_symmetric_objects_get_the_symmetry_aware_error_too(tiny_setup):
    from effgrot_jax import symmetry

    trained, encoder, objects = tiny_setup
    about_z = symmetry.symmetry_rotations({"symmetries_continuous": [{"axis": [0, 0, 1]}]}, step_deg=5.0)
    marked = [objects[0]._replace(symmetries=about_z), objects[1]]
    errors = protocol.per_query_errors(trained, marked, [4])[4]
    assert "symmetry_aware" in errors["obj0"] and "symmetry_aware" not in errors["obj1"]
    aware = errors["obj0"]["symmetry_aware"]
    assert np.all(aware["model"] <= errors["obj0"]["model"] + 1e-3)  # the identity is in the group (float32 plain)
    assert np.all(aware["oracle"] <= errors["obj0"]["oracle"] + 1e-3)
    assert aware["model"].mean() < errors["obj0"]["model"].mean() - 1.0  # a group about z helps somewhere
    results = protocol.evaluate_objects(trained, marked, [4])
    per_object = results["refs"]["4"]["per_object"]
    assert per_object["obj0"]["symmetric"] and not per_object["obj1"]["symmetric"]
    assert per_object["obj0"]["symmetry_aware"]["model"] == protocol.metrics(aware["model"])
    assert per_object["obj1"]["symmetry_aware"]["oracle"] == per_object["obj1"]["oracle"]
    table = protocol.format_table(results)
    assert "model~sym" in table and "symmetric objects (1)" in table and "obj0:" in table
    assert np.all(aware["latent_nn"] <= errors["obj0"]["latent_nn"] + 1e-3)
    # Onboarded with its symmetries, the symmetric object's references carry their canonical labels;
    # the other object, and the methods that only copy a reference's rotation, are as before.
    onboarded = protocol.per_query_errors(trained, marked, [4], onboard_symmetries=True)[4]
    np.testing.assert_array_equal(onboarded["obj1"]["model"], errors["obj1"]["model"])
    for method in ("oracle", "latent_nn"):
        np.testing.assert_allclose(onboarded["obj0"]["symmetry_aware"][method], aware[method], atol=1e-2)
    assert not np.allclose(onboarded["obj0"]["symmetry_aware"]["model"], aware["model"], atol=1e-2)


def test_inplane_aug_only_adds_references(tiny_setup):
    trained, encoder, objects = tiny_setup
    plain = protocol.per_query_errors(trained, objects[:1], [4])
    aug = protocol.per_query_errors(trained, objects[:1], [4], inplane_aug="always")
    assert np.all(aug[4]["obj0"]["oracle"] <= plain[4]["obj0"]["oracle"] + 1e-3)
    assert np.any(aug[4]["obj0"]["oracle"] < plain[4]["obj0"]["oracle"] - 1.0)


def test_eval_object_with_separate_queries(tiny_setup):
    trained, encoder, objects = tiny_setup
    pool, queries = objects[0], _blob_object("q", 7, seed=0)
    results = protocol.evaluate_objects(trained, [EvalObject("x", pool, queries)], [20])
    assert results["refs"]["20"]["per_object"]["x"]["queries"] == 7


def test_queries_are_seen_through_their_query_images(tiny_setup):
    trained, _, objects = tiny_setup
    obj, other = objects
    plain = protocol.per_query_errors(trained, [obj], [4])[4]["obj0"]
    same = protocol.per_query_errors(trained, [obj._replace(query_images=obj.images)], [4])[4]["obj0"]
    swapped = protocol.per_query_errors(trained, [obj._replace(query_images=other.images)], [4])[4]["obj0"]
    for method in protocol.METHODS:
        np.testing.assert_array_equal(same[method], plain[method])
    np.testing.assert_array_equal(swapped["oracle"], plain["oracle"])  # the oracle never looks at images
    assert not np.allclose(swapped["latent_nn"], plain["latent_nn"]) or not np.allclose(
        swapped["model"], plain["model"]
    )
    with pytest.raises(ValueError, match="query_images"):
        protocol.check_inputs([obj._replace(query_images=obj.images[:3])], [4])


def test_views_of_another_size_are_resized_to_the_crop_size(tiny_setup):
    trained, encoder, objects = tiny_setup
    obj = objects[0]
    big = obj._replace(images=np.stack([cv2.resize(im, (64, 64), interpolation=cv2.INTER_LINEAR) for im in obj.images]))
    np.testing.assert_allclose(trained.encode(big.images), trained.encode(obj.images), atol=0.03)
    errors = protocol.per_query_errors(trained, [big], [4])
    assert errors[4]["obj0"]["model"].shape == (16,)


def test_bad_inputs_fail_before_evaluation(tiny_setup, tmp_path):
    trained, encoder, objects = tiny_setup
    with pytest.raises(ValueError, match="fewer than"):
        protocol.check_inputs(objects, [20])
    other = _pool_encoder("pool-other")
    trained.save(tmp_path / "saved")
    with pytest.raises(ValueError, match="encoder mismatch"):
        predictor.load(tmp_path / "saved", other)
    wide = _pool_encoder(channels=4)
    with pytest.raises(ValueError, match="encoder and crop size"):
        predictor.Predictor(trained.net, trained.variables, wide, trained.crop_size)
    with pytest.raises(ValueError, match="unknown dataset format"):
        datasets.load("shapenet", ".", split="test", crop_size=32)
    with pytest.raises(ValueError, match="not a directory"):
        datasets.load("renders", "/nonexistent/dir", split="test", crop_size=32)
    with pytest.raises(ValueError, match="--refs"):
        parse_counts("16,x", "--refs")


@pytest.fixture
def cli(tiny_setup, make_renders, monkeypatch, tmp_path):
    """The command line on a data_gen folder, with the checkpoint loader giving the tiny model."""
    trained, _, _ = tiny_setup
    data = make_renders(splits={"train": 1, "test": 2}, num_views=12, size=32)
    monkeypatch.setattr(predictor, "load", lambda path: trained)
    (tmp_path / "ckpt").mkdir()
    return lambda *extra: evaluate.main(
        ["--checkpoint", str(tmp_path / "ckpt"), "--data", str(data), "--out", str(tmp_path / "results.json"), *extra]
    ), tmp_path


def test_command_line_writes_the_documented_schema(cli, capsys):
    run, tmp_path = cli
    run("--refs", "4,8")
    results = json.loads((tmp_path / "results.json").read_text())
    assert {"checkpoint", "data", "encoder", "objects", "refs"} <= set(results)
    assert results["objects"] == 2 and results["split"] == "test" and results["format"] == "renders"
    assert set(results["refs"]) == {"4", "8"}
    assert set(results["refs"]["8"]["per_object"]) == {"test_000", "test_001"}
    assert results["refs"]["8"]["per_object"]["test_000"]["queries"] == 4
    assert "latent_nn" in capsys.readouterr().out  # the table


def test_command_line_bad_inputs(cli):
    run, _ = cli
    with pytest.raises(SystemExit, match="fewer than"):
        run("--refs", "4,12")
    with pytest.raises(SystemExit, match="unknown dataset format"):
        run("--format", "shapenet")
    with pytest.raises(SystemExit, match="not in split"):
        run("--objects", "train_000")
    with pytest.raises(SystemExit, match="--category"):
        run("--format", "co3d")


def test_command_line_on_a_bop_dataset(cli, tmp_path):
    from test_bop import write_bop

    run, _ = cli
    root = tmp_path / "lm"
    (root / "models").mkdir(parents=True)
    cylinder = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    (root / "models" / "models_info.json").write_text(json.dumps({"1": {}, "2": cylinder}))
    write_bop(root, "train", 0, 4, seed=0)
    write_bop(root, "test", 1, 3, seed=1)
    results = run("--format", "bop", "--data", str(root), "--refs", "2,4", "--objects", "2")
    assert results["objects"] == 1 and results["split"] == "test"
    entry = results["refs"]["4"]["per_object"]["obj_000002"]
    assert entry["queries"] == 3 and entry["symmetric"]
    assert entry["symmetry_aware"]["model"]["mean_err"] <= entry["model"]["mean_err"]
    uncorrected = run("--format", "bop", "--data", str(root), "--refs", "4", "--correction", "none")
    assert uncorrected["objects"] == 2
