"""Training: the step, a tiny end-to-end run, kill/resume, several devices, bad input."""

import importlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import chex
import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from effgrot_jax import (
    confidence,
    configs,
    latent_cache,
    model,
    objective,
    predictor,
    protocol,
    rotations,
    segmenter,
    train,
)
from effgrot_jax.configs import tiny
from effgrot_jax.datasets import renders
from effgrot_jax.datasets.types import ObjectViews

TINY_CONFIG = str(Path(configs.__file__).parent / "tiny.py")


def _env(tmp_root: Path, **extra) -> dict:
    # A persistent compilation cache shared by this file's subprocesses: later runs skip compiling.
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    return dict(env, JAX_COMPILATION_CACHE_DIR=str(tmp_root / "jax_cache"), JAX_PLATFORMS="cpu", **extra)


def _train_command(data: Path, workdir: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "effgrot_jax.train",
        f"--config={TINY_CONFIG}",
        f"--config.data.path={data}",
        f"--workdir={workdir}",
    ]


@pytest.fixture(scope="module")
def tmp_root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("train")


@pytest.fixture(scope="module")
def reference_run(tiny_renders, tmp_root) -> Path:
    """The tiny config trained uninterrupted through the command line."""
    workdir = tmp_root / "reference"
    result = subprocess.run(
        _train_command(tiny_renders, workdir), env=_env(tmp_root), capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return workdir


def _metrics(workdir: Path) -> list[dict]:
    return [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]


# ----------------------------------------------------------------------------- augmentation


def test_augmentation_changes_labels_but_keeps_relative_rotations():
    key = jax.random.key(0)
    refs = rotations.random_rotations(jax.random.key(1), (3, 5))
    queries = rotations.random_rotations(jax.random.key(2), (3, 4))
    keys = jax.random.split(key, 3)
    new_refs, new_queries = jax.jit(jax.vmap(objective.augment_rotations))(keys, refs, queries)
    chex.assert_shape(new_refs, (3, 5, 3, 3))
    before = jnp.concatenate([refs, queries], axis=1)
    after = jnp.concatenate([new_refs, new_queries], axis=1)
    assert float(jnp.min(rotations.geodesic_angle_deg(before, after))) > 1.0  # every label moved
    # With object-to-camera R and R' = R R_o (a new object frame), the relative rotation between two
    # views in camera axes, R_i R_j^T, is invariant, and so is their geodesic distance. (R_i^T R_j,
    # the relative rotation in object axes, is conjugated by R_o instead.)
    relative = lambda r: r[:, :, None] @ jnp.swapaxes(r[:, None, :], -1, -2)  # noqa: E731  R_i R_j^T
    np.testing.assert_allclose(relative(after), relative(before), atol=1e-5)
    angles = lambda r: rotations.geodesic_angle(r[:, :, None], r[:, None, :])  # noqa: E731
    np.testing.assert_allclose(angles(after), angles(before), atol=1e-4)
    # One R_o per object: the same for all of that object's views, different across objects.
    r_o = jnp.swapaxes(before, -1, -2) @ after
    np.testing.assert_allclose(r_o, jnp.broadcast_to(r_o[:, :1], r_o.shape), atol=1e-5)
    assert float(rotations.geodesic_angle_deg(r_o[0, 0], r_o[1, 0])) > 1.0


def test_retrieval_loss_rewards_scores_that_pick_the_nearest_reference():
    refs = rotations.random_rotations(jax.random.key(3), (16,))
    queries = rotations.random_rotations(jax.random.key(4), (10,))
    angles = rotations.geodesic_angle_deg(queries[:, None], refs[None])
    nearest, nearest_acc = objective.retrieval_loss(-angles / 5.0, refs, queries, target_deg=5.0)
    oracle_acc = float(jnp.mean(angles.min(-1) < 15.0) * 100.0)
    assert float(nearest_acc) == pytest.approx(oracle_acc)
    # Scores equal to the target's logits: the loss is the targets' entropy, its minimum.
    targets = jax.nn.softmax(-angles / 5.0, axis=-1)
    entropy = -jnp.mean(jnp.sum(targets * jnp.log(targets.clip(1e-30)), -1))
    assert float(nearest) == pytest.approx(float(entropy), abs=1e-4)
    farthest, _ = objective.retrieval_loss(angles / 5.0, refs, queries, target_deg=5.0)
    assert float(farthest) > float(nearest) + 5.0


def test_object_loss_adds_the_weighted_retrieval_loss_and_trains_the_head():
    net = model.EffGRot(embed_dim=32, depth=2, num_heads=4, retrieval_dim=8)
    variables = model.init_variables(net, jax.random.key(0), (2, 2, 4))
    keys = jax.random.split(jax.random.key(5), 4)
    ref_latents, query_latents = jax.random.normal(keys[0], (6, 2, 2, 4)), jax.random.normal(keys[1], (3, 2, 2, 4))
    ref_R, query_R = rotations.random_rotations(keys[2], (6,)), rotations.random_rotations(keys[3], (3,))
    args = (ref_latents, ref_R, query_latents, query_R)
    settings = tiny.get_config().train.retrieval
    loss, metrics = objective.object_loss(net, variables, *args, retrieval=settings)
    assert set(metrics) == {"train_acc15", "retrieval_acc15", "retrieval_loss"}
    plain, _ = objective.object_loss(net, variables, *args, retrieval={**settings, "weight": 0.0})
    assert float(loss) == pytest.approx(float(plain) + settings.weight * float(metrics["retrieval_loss"]), rel=1e-5)
    grads = jax.grad(lambda p: objective.object_loss(net, {**variables, "params": p}, *args, retrieval=settings)[0])(
        variables["params"]
    )
    assert float(jnp.abs(grads["retrieval_proj"]["kernel"]).max()) > 0
    assert float(jnp.abs(grads["retrieval_log_scale"])) > 0


# ----------------------------------------------------------------------------- the tiny run


def test_tiny_run_learns_and_writes_its_outputs(reference_run):
    records = _metrics(reference_run)
    losses = [r["loss"] for r in records if "loss" in r]
    assert len(losses) == tiny.get_config().train.num_steps
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:3]), losses
    assert any("val/acc15@8" in r and "val/oracle_acc15@8" in r for r in records)
    for name in ("curves.png", "config.json", "encoder.json"):
        assert (reference_run / name).is_file(), name
    assert list((reference_run / "tensorboard").iterdir())
    kept = sorted(int(p.name) for p in (reference_run / "checkpoints").iterdir() if p.name.isdigit())
    assert kept == [30, 40]  # keep=2, every 10 steps and at the end


def test_non_finite_metrics_stop_training_naming_step_and_metric():
    train.check_finite([{"loss": 1.0, "grad_norm": 2.0}] * 3, first_step=11)
    with pytest.raises(FloatingPointError, match=r"`grad_norm` is inf at step 12"):
        train.check_finite([{"loss": 1.0, "grad_norm": 2.0}, {"loss": 1.0, "grad_norm": np.inf}], first_step=11)
    with pytest.raises(FloatingPointError, match=r"`loss` is nan at step 5"):
        train.check_finite([{"loss": np.float32(np.nan)}], first_step=5)


def test_step_learns_without_augmentation(tiny_renders, stub_encoder, tmp_path):
    """With a stand-in encoder that keeps appearance (random TAESD latents barely vary between
    views) and no rotation augmentation, the loss falls well below 2, the loss of predicting 0."""
    config = tiny.get_config()
    config.data.path = str(tiny_renders)
    config.train.update(num_steps=150, rotation_augmentation=False)
    config.eval.every_steps = config.checkpoint.every_steps = 1000
    train.train_and_evaluate(config, tmp_path / "run", progress=False, encoder=stub_encoder(channels=8))
    losses = [r["loss"] for r in _metrics(tmp_path / "run") if "loss" in r]
    assert np.mean(losses[-20:]) < 1.7, losses[-20:]


def test_on_the_fly_encoding_with_backgrounds_trains(tiny_renders, stub_encoder, tmp_path):
    config = tiny.get_config()
    config.data.update(path=str(tiny_renders), on_the_fly_encoding=True, backgrounds="builtin", background_variants=2)
    config.train.update(num_steps=3, num_refs=(4,))
    config.eval.every_steps = 1000
    state = train.train_and_evaluate(config, tmp_path / "run", progress=False, encoder=stub_encoder(channels=8))
    assert int(state.step) == 3
    assert np.isfinite([r["loss"] for r in _metrics(tmp_path / "run") if "loss" in r]).all()
    assert (tiny_renders / "latents" / "stub-1-32-builtin2").is_dir()  # the statistics' cache


def test_load_trained_from_workdir_and_checkpoint_folder(reference_run):
    trained = predictor.load(reference_run)
    assert trained.step == 40 and trained.encoder_name == "taesd"
    assert trained.encoder_fingerprint == json.loads((reference_run / "encoder.json").read_text())["fingerprint"]
    assert trained.config.train.num_refs == (4, 8) and trained.net.embed_dim == 32
    earlier = predictor.load(reference_run / "checkpoints" / "30")
    assert earlier.step == 30
    diff = jax.tree.map(
        lambda a, b: float(np.abs(np.asarray(a) - np.asarray(b)).max()),
        trained.variables["params"],
        earlier.variables["params"],
    )
    assert max(jax.tree.leaves(diff)) > 0
    std = trained.variables["latent_stats"]["std"]
    chex.assert_shape(std, (4,))
    assert np.all(std > 0) and not np.allclose(std, 1.0)
    with pytest.raises(ValueError, match="neither a training workdir nor a checkpoint"):
        predictor.load(reference_run / "tensorboard")


def test_inference_export_round_trips(reference_run, tmp_path):
    trained = predictor.load(reference_run)
    predictor.main(["export", str(reference_run), str(tmp_path / "export")])
    assert sorted(p.name for p in (tmp_path / "export").iterdir()) == ["predictor.json", "variables.safetensors"]
    exported = predictor.load(tmp_path / "export")
    assert exported.step == trained.step and exported.net == trained.net
    assert exported.encoder_fingerprint == trained.encoder_fingerprint
    assert exported.config.train.num_refs == trained.config.train.num_refs
    chex.assert_trees_all_close(exported.variables, jax.tree.map(np.asarray, trained.variables), atol=0)
    assert (exported.estimate, exported.inplane_aug) == ("regression", "never")
    # configure changes what it is given and keeps the rest.
    predictor.main(["configure", str(tmp_path / "export"), str(tmp_path / "c"), "--estimate", "checked_regression"])
    predictor.main(["configure", str(tmp_path / "c"), str(tmp_path / "c"), "--inplane-aug", "auto"])
    predictor.main(["configure", str(tmp_path / "c"), str(tmp_path / "c"), "--flag-threshold", "57.5"])
    configured = predictor.load(tmp_path / "c")
    assert (configured.estimate, configured.inplane_aug) == ("checked_regression", "auto")
    assert configured.flag_threshold == 57.5
    chex.assert_trees_all_close(configured.variables, exported.variables, atol=0)
    assert exported.flag_threshold == confidence.FLAG_THRESHOLD
    with pytest.raises(ValueError, match="flag_threshold"):
        configured.with_flag_threshold(-1.0)
    # Folders written before the in-plane policy and the flag threshold were saved onboard without
    # rolls and flag at the default threshold.
    meta_path = tmp_path / "c" / "predictor.json"
    meta = json.loads(meta_path.read_text())
    del meta["inplane_aug"], meta["flag_threshold"]
    meta_path.write_text(json.dumps(meta))
    old = predictor.load(tmp_path / "c")
    assert (old.inplane_aug, old.flag_threshold) == ("never", confidence.FLAG_THRESHOLD)


def test_attached_segmenter_is_saved_loaded_and_used(reference_run, tmp_path):
    """``predictor attach-segmenter``: the model folder carries the segmenter, and every crop goes
    through it; a segmenter that calls everything background makes every crop black."""
    trained = predictor.load(reference_run)
    widths = (4, 8)
    variables = jax.tree.map(np.asarray, segmenter.init_variables(jax.random.key(0), widths, trained.crop_size))
    variables["params"]["Conv_0"] = jax.tree.map(np.zeros_like, variables["params"]["Conv_0"])
    variables["params"]["Conv_0"]["bias"][:] = -30.0  # the 1x1 output convolution
    segmenter.save(tmp_path / "seg", segmenter.Segmenter(widths, variables))
    predictor.main(["attach-segmenter", str(reference_run), str(tmp_path / "seg"), str(tmp_path / "with")])
    loaded = predictor.load(tmp_path / "with")
    assert (
        loaded.segmenter.widths == widths
        and json.loads((tmp_path / "with" / "predictor.json").read_text())["segmenter"]
    )
    images = np.random.default_rng(0).integers(0, 256, (3, trained.crop_size, trained.crop_size, 3), np.uint8)
    np.testing.assert_allclose(loaded.foreground(images), 0.0, atol=1e-6)
    np.testing.assert_allclose(loaded.encode(images), trained.encode(np.zeros_like(images)), atol=1e-5)
    np.testing.assert_allclose(loaded.encoder_input(images), 0.0, atol=1e-6)
    np.testing.assert_allclose(trained.encoder_input(images), images / 255.0, atol=1e-7)
    onboarded = loaded.onboard(images, np.broadcast_to(np.eye(3), (3, 3, 3)))
    np.testing.assert_allclose(
        loaded.predict(onboarded, images), loaded.predict_latents(onboarded, loaded.encode(images)), atol=1e-5
    )
    predictor.main(
        ["attach-segmenter", str(reference_run), str(tmp_path / "seg"), str(tmp_path / "still"), "--no-recentre"]
    )
    assert predictor.load(tmp_path / "still").segmenter.recentre is False
    predictor.main(["attach-segmenter", str(tmp_path / "with"), "none", str(tmp_path / "without")])
    assert predictor.load(tmp_path / "without").segmenter is None
    with pytest.raises(ValueError, match="no segmenter"):
        trained.foreground(images)


def test_queries_go_through_the_segmenter_at_their_own_symmetries(reference_run, tmp_path):
    """``attach-segmenter --symmetries 8 --query-symmetries 1``: references are encoded at 8, queries
    at 1, in predict and in the evaluation protocol alike."""
    trained = predictor.load(reference_run)
    widths = (4, 8)
    seg = segmenter.Segmenter(widths, segmenter.init_variables(jax.random.key(0), widths, trained.crop_size))
    segmenter.save(tmp_path / "seg", seg)
    attach = ["attach-segmenter", str(reference_run), str(tmp_path / "seg")]
    predictor.main([*attach, str(tmp_path / "apart"), "--symmetries", "8", "--query-symmetries", "1"])
    predictor.main([*attach, str(tmp_path / "same"), "--symmetries", "8", "--query-symmetries", "8"])
    apart, same = predictor.load(tmp_path / "apart"), predictor.load(tmp_path / "same")
    assert apart.encodes_queries_apart and not same.encodes_queries_apart and same.segmenter.query_symmetries is None
    assert not same.with_segmenter(same.segmenter._replace(query_symmetries=8)).encodes_queries_apart
    assert apart.image_encoder.fingerprint == same.image_encoder.fingerprint
    assert apart.query_encoder.fingerprint == trained.with_segmenter(seg).image_encoder.fingerprint
    images = np.random.default_rng(0).integers(0, 256, (4, trained.crop_size, trained.crop_size, 3), np.uint8)
    query_latents = apart.encode_queries(images)
    np.testing.assert_allclose(query_latents, trained.with_segmenter(seg).encode(images), atol=1e-5)
    assert np.abs(query_latents - apart.encode(images)).max() > 1e-3  # 8 symmetries are not 1
    predictor.main([*attach, str(tmp_path / "sharper"), "--query-mask-power", "3"])
    sharper = predictor.load(tmp_path / "sharper")
    assert sharper.encodes_queries_apart and sharper.segmenter.query_mask_power == 3.0
    assert sharper.image_encoder.fingerprint == trained.with_segmenter(seg).image_encoder.fingerprint
    np.testing.assert_allclose(
        sharper.encode_queries(images), trained.with_segmenter(seg._replace(mask_power=3.0)).encode(images), atol=1e-5
    )
    np.testing.assert_allclose(  # what the demo shows of a query
        sharper.encoder_input(images, queries=True),
        trained.with_segmenter(seg._replace(mask_power=3.0)).encoder_input(images),
    )
    with pytest.raises(ValueError, match="--query-mask-power. must be a positive number, got 0.0"):
        predictor.main([*attach, str(tmp_path / "bad"), "--query-mask-power", "0"])
    assert not (tmp_path / "bad").exists()
    onboarded = apart.onboard(images, np.broadcast_to(np.eye(3), (4, 3, 3)))
    np.testing.assert_allclose(
        apart.predict(onboarded, images), apart.predict_latents(onboarded, query_latents), atol=1e-5
    )
    views = ObjectViews("obj", images, np.broadcast_to(np.eye(3), (4, 3, 3)).astype(np.float32), None)
    pool_latents, protocol_queries = protocol.encode_object(apart, views)
    np.testing.assert_allclose(pool_latents, apart.encode(images), atol=1e-6)
    np.testing.assert_allclose(protocol_queries, query_latents, atol=1e-6)
    assert protocol.encode_object(same, views)[1] is None  # the pool's latents serve


def test_query_mask_choices_keep_each_querys_least_spread_prediction(reference_run, tmp_path, monkeypatch):
    """``query_mask_choices``: each query is also encoded at the other powers, and predict keeps, query by
    query, the encoding whose attention spread is smallest; saved, configured, and used by the protocol.
    (The tiny net's spreads favour one power everywhere, so the spreads predict sees are drawn here.)"""
    trained = predictor.load(reference_run)
    widths = (4, 8)
    seg = segmenter.Segmenter(widths, segmenter.init_variables(jax.random.key(0), widths, trained.crop_size))
    plain = trained.with_segmenter(seg)
    choosing = plain.with_query_mask_choices([0.5, 3])
    assert choosing.query_mask_choices == (0.5, 3.0)
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (6, trained.crop_size, trained.crop_size, 3), np.uint8)
    onboarded = plain.onboard(images[:4], np.asarray(rotations.random_rotations(jax.random.key(1), (4,))))
    queries = rng.integers(0, 256, (24, trained.crop_size, trained.crop_size, 3), np.uint8)
    candidates = [
        plain.with_segmenter(seg._replace(query_mask_power=power)).predict(onboarded, queries, return_attention=True)
        for power in (1.0, 0.5, 3.0)
    ]
    true_spreads = [confidence.attention_spread_deg(R, a, onboarded.rotations) for R, a in candidates]
    assert np.abs(true_spreads[2] - true_spreads[0]).max() > 1e-3  # the powers are not the same encoding
    spreads = rng.random((3, 24))  # one row per call: the segmenter's own power first, then the choices
    drawn = iter(spreads)
    monkeypatch.setattr(confidence, "attention_spread_deg", lambda *_: next(drawn))
    kept = np.argmin(spreads, axis=0)
    R, attention = choosing.predict(onboarded, queries, return_attention=True)
    chex.assert_shape((R, attention), [(24, 3, 3), (24, 4)])
    for q, c in enumerate(kept):
        np.testing.assert_allclose(R[q], candidates[c][0][q], atol=1e-6)
        np.testing.assert_allclose(attention[q], candidates[c][1][q], atol=1e-6)
    monkeypatch.undo()
    least = np.argmin(true_spreads, axis=0)
    expected = np.stack([R for R, _ in candidates])[least, np.arange(len(least))]
    np.testing.assert_allclose(choosing.predict(onboarded, queries), expected, atol=1e-6)
    assert predictor.load(choosing.save(tmp_path / "choosing")).query_mask_choices == (0.5, 3.0)
    predictor.main(["configure", str(tmp_path / "choosing"), str(tmp_path / "cleared"), "--query-mask-choices"])
    assert predictor.load(tmp_path / "cleared").query_mask_choices == ()
    views = ObjectViews("obj", queries[:12], np.asarray(rotations.random_rotations(jax.random.key(2), (12,))), None)
    out = protocol.object_predictions(choosing, views, 4)
    _, query_idx, _ = protocol._split(views, 4)
    np.testing.assert_allclose(out["model"], choosing.predict(out["onboarded"], queries[:12][query_idx]), atol=1e-6)
    twin = ObjectViews("obj", queries[12:], views.rotations, None)  # the same references, other looks
    spreads = iter([1.0, 1.0, 0.0])  # power 3 is the least spread for every twin query
    monkeypatch.setattr(confidence, "attention_spread_deg", lambda R, *_: np.full(len(R), next(spreads)))
    twin_model = protocol.twin_predictions(choosing, out, twin, 4)["model"]
    monkeypatch.undo()
    sharp = plain.with_segmenter(seg._replace(query_mask_power=3.0))
    np.testing.assert_allclose(twin_model, sharp.predict(out["onboarded"], queries[12:][query_idx]), atol=1e-6)
    with pytest.raises(ValueError, match="`query_mask_choices` are powers of a segmenter's foreground"):
        trained.with_query_mask_choices([3])
    with pytest.raises(ValueError, match="`query_mask_choices` must be a positive number, got -1"):
        plain.with_query_mask_choices([-1])


def _blackout_segmenter(folder: Path, crop_size: int, bias: float = -30.0) -> Path:
    """A segmenter that calls every pixel background (every crop turns black), saved to ``folder``."""
    widths = (4, 8)
    variables = jax.tree.map(np.asarray, segmenter.init_variables(jax.random.key(0), widths, crop_size))
    variables["params"]["Conv_0"] = jax.tree.map(np.zeros_like, variables["params"]["Conv_0"])
    variables["params"]["Conv_0"]["bias"][:] = bias  # the 1x1 output convolution
    return segmenter.save(folder, segmenter.Segmenter(widths, variables))


def test_training_behind_a_segmenter_caches_its_output_and_exports_it(tiny_renders, tmp_path):
    """``config.segmenter.path``: the caches hold latents of the segmenter's output (here all black),
    the run's model carries the segmenter, and a workdir is not resumed behind another segmenter."""
    config = tiny.get_config()
    config.data.path = str(tiny_renders)
    config.segmenter.path = str(_blackout_segmenter(tmp_path / "seg", config.data.crop_size))
    config.train.num_steps = 2
    train.train_and_evaluate(config, tmp_path / "run", progress=False)
    trained = predictor.load(tmp_path / "run")
    assert trained.segmenter is not None and trained.segmenter.widths == (4, 8)
    images = np.random.default_rng(0).integers(0, 256, (2, config.data.crop_size, config.data.crop_size, 3), np.uint8)
    black = trained.with_segmenter(None).encode(np.zeros_like(images))
    np.testing.assert_allclose(trained.encode(images), black, atol=1e-5)
    fingerprint = trained.image_encoder.fingerprint
    assert "+seg-" in fingerprint
    folder = latent_cache.cache_dir(
        tiny_renders, fingerprint, config.data.crop_size, latent_cache.background_key("none", 1)
    )
    np.testing.assert_allclose(
        latent_cache.load(folder, ["train_000"]).latents[0][0, 0], black[0], atol=1e-4
    )  # stored as float16
    predictor.main(["export", str(tmp_path / "run"), str(tmp_path / "exported")])
    assert predictor.load(tmp_path / "exported").image_encoder.fingerprint == fingerprint

    config.segmenter.path = str(_blackout_segmenter(tmp_path / "other", config.data.crop_size, bias=-20.0))
    with pytest.raises(ValueError, match="was trained with encoder"):
        train.train_and_evaluate(config, tmp_path / "run", progress=False)
    _blackout_segmenter(tmp_path / "seg", config.data.crop_size, bias=-20.0)  # the run's segmenter replaced
    with pytest.raises(ValueError, match="with its segmenter"):
        predictor.load(tmp_path / "run")
    config.segmenter.path = str(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="config.segmenter.path"):
        train.train_and_evaluate(config, tmp_path / "fresh", progress=False)
    assert not (tmp_path / "fresh").exists()


def test_validation_gives_the_numbers_of_the_evaluation_protocol(reference_run, tiny_renders):
    """Training validation and the evaluation protocol on the same latents agree exactly."""
    trained = predictor.load(reference_run)
    names = renders.open_renders(tiny_renders).object_names("val")
    directory = latent_cache.cache_dir(
        tiny_renders, trained.encoder_fingerprint, trained.crop_size, latent_cache.background_key("none", 1)
    )
    data = latent_cache.load(directory, names)
    validation = train.validate(trained, train.cached_val_set(data, max_objects=2), (4, 8))
    objects = [renders.open_renders(tiny_renders).load(n) for n in names[:2]]
    evaluated = protocol.evaluate_objects(trained, objects, (4, 8), latents=[(x[:, 0], None) for x in data.latents[:2]])
    assert set(validation) == {"val/acc15@4", "val/oracle_acc15@4", "val/acc15@8", "val/oracle_acc15@8"}
    for k in ("4", "8"):
        assert validation[f"val/acc15@{k}"] == evaluated["refs"][k]["model"]["acc15"]
        assert validation[f"val/oracle_acc15@{k}"] == evaluated["refs"][k]["oracle"]["acc15"]
    # Encoding the same views (float32 latents instead of the cache's float16) changes nothing visible.
    encoded = protocol.evaluate_objects(trained, objects, (8,))["refs"]["8"]
    assert abs(encoded["model"]["acc15"] - validation["val/acc15@8"]) <= 100 / 24 + 1e-9
    assert encoded["oracle"]["acc15"] == validation["val/oracle_acc15@8"]
    # Rolled references need images: latents alone are refused, naming the object.
    latents_only = [objects[0]._replace(images=None)]
    with pytest.raises(ValueError, match=f"object {objects[0].name!r}: in-plane rolled references need its images"):
        protocol.evaluate_objects(
            trained, latents_only, (4,), inplane_aug="always", latents=[(data.latents[0][:, 0], None)]
        )


def test_sigkill_then_resume_matches_uninterrupted_run(reference_run, tiny_renders, tmp_root):
    workdir = tmp_root / "killed"
    process = subprocess.Popen(
        _train_command(tiny_renders, workdir), env=_env(tmp_root), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    metrics = workdir / "metrics.jsonl"
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and process.poll() is None:
        if metrics.exists() and len(metrics.read_text().splitlines()) >= 13:  # past the step-10 checkpoint
            break
        time.sleep(0.005)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert process.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    steps = sorted(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())
    assert steps and steps[-1] < 40, steps

    result = subprocess.run(
        _train_command(tiny_renders, workdir), env=_env(tmp_root), capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-3000:]
    resumed, reference = predictor.load(workdir), predictor.load(reference_run)
    assert resumed.step == reference.step == 40
    chex.assert_trees_all_close(resumed.variables["params"], reference.variables["params"], atol=1e-6, rtol=0)
    logged = [r["step"] for r in _metrics(workdir) if "loss" in r]
    assert logged == list(range(1, 41))  # entries past the restored step were dropped, not duplicated


# ----------------------------------------------------------------------------- several devices

_MULTI_DEVICE_SCRIPT = """
import json, jax, numpy as np, optax
from effgrot_jax import model, rotations, train
from effgrot_jax.configs import tiny
assert jax.local_device_count() == 4, jax.devices()
config = tiny.get_config()
net = model.net_from_config(config.model)
# Plain SGD: Adam's first step, lr * g / (|g| + eps), turns float rounding in tiny gradients into
# differences of order lr, which would hide what is tested here (the cross-device averaging).
optimizer, schedule = optax.sgd(0.1), optax.constant_schedule(0.1)
stats = {"mean": np.full(4, 0.1, np.float32), "std": np.full(4, 2.0, np.float32)}
rng = np.random.default_rng(0)
lat = rng.normal(size=(4, 10, 4, 4, 4)).astype(np.float16)
R = np.asarray(rotations.random_rotations(jax.random.key(1), (4, 10)))
batch = {"ref_latents": lat[:, :6], "ref_rotations": R[:, :6], "query_latents": lat[:, 6:], "query_rotations": R[:, 6:]}
init = jax.jit(train.init_state, static_argnums=(0, 1, 3))
results = []
for devices in (jax.devices()[:1], jax.devices()):
    mesh = train.make_mesh(devices)
    state = train.replicate(init(net, optimizer, jax.random.key(0), (4, 4, 4), stats), mesh)
    step = train.make_train_step(net, optimizer, schedule, mesh)
    initial = jax.tree.map(np.asarray, state.params)
    state, metrics = step(state, train.shard_batch(batch, mesh), jax.random.key(7))
    results.append((jax.tree.map(np.asarray, state.params), float(metrics["loss"]),
                    len(state.params["latent_proj"]["kernel"].sharding.device_set)))
(p1, l1, n1), (p4, l4, n4) = results
diff = max(float(np.abs(a - b).max()) for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(p4)))
moved = max(float(np.abs(a - b).max()) for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(initial)))
print(json.dumps({"diff": diff, "moved": moved, "loss1": l1, "loss4": l4, "devices": [n1, n4]}))
"""


def test_four_devices_match_one_device(tmp_root):
    env = _env(tmp_root, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    result = subprocess.run(
        [sys.executable, "-c", _MULTI_DEVICE_SCRIPT], env=env, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-3000:]
    out = json.loads(result.stdout.strip().splitlines()[-1])
    assert out["devices"] == [1, 4]
    assert out["diff"] <= 1e-5 and out["moved"] > 1e-2, out
    assert abs(out["loss1"] - out["loss4"]) <= 1e-5, out


# ----------------------------------------------------------------------------- bad input


def _config(data_path):
    config = tiny.get_config()
    config.data.path = str(data_path)
    return config


@pytest.mark.parametrize(
    "case, message",
    [
        ("missing", "does not exist"),
        ("empty", "no manifest.json"),
        ("version", "format_version 2 is not supported"),
        ("few_views", "fewer views than K \\+ Q = 8 \\+ 4 = 12"),
    ],
)
def test_bad_dataset_is_refused_before_training(case, message, make_renders, tmp_path):
    if case == "missing":
        data = tmp_path / "nowhere"
    elif case == "empty":
        data = tmp_path / "empty"
        data.mkdir()
    elif case == "version":
        data = make_renders(splits={"train": 4}, num_views=12, format_version=2)
    else:
        data = make_renders(splits={"train": 4}, num_views=10)
    workdir = tmp_path / "run"
    with pytest.raises(ValueError, match=message):
        train.train_and_evaluate(_config(data), workdir, progress=False)
    assert not workdir.exists()


def test_cache_from_another_encoder_is_refused(make_renders, tmp_path):
    data = make_renders(splits={"train": 4}, num_views=12)
    config = _config(data)
    from effgrot_jax import encoders, latent_cache

    encoder = encoders.random_encoder("taesd", 0)
    folder = latent_cache.cache_dir(
        data, encoder.fingerprint, config.data.crop_size, latent_cache.background_key("none", 1)
    )
    folder.mkdir(parents=True)
    info = {
        "cache_format_version": 1,
        "encoder_name": "taef2",
        "encoder_fingerprint": "taef2-0123456789ab",
        "crop_size": 32,
        "backgrounds": "none",
        "variants": 1,
    }
    (folder / "cache.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match="computed with encoder 'taef2'"):
        train.train_and_evaluate(config, tmp_path / "run", progress=False)


def test_unset_data_path_is_refused(tmp_path):
    with pytest.raises(ValueError, match="config.data.path"):
        train.train_and_evaluate(tiny.get_config(), tmp_path / "run", progress=False)


@pytest.mark.parametrize(
    "update, message",
    [
        (dict(grey_object_prob=0.3, on_the_fly_encoding=True), "grey_object_prob` needs cached latents"),
        (dict(grey_object_prob=1.5), r"grey_object_prob` must be in \[0, 1\]"),
    ],
)
def test_bad_grey_object_setting_is_refused_before_training(update, message, make_renders, tmp_path):
    config = _config(make_renders(splits={"train": 4}, num_views=12))
    config.data.update(**update)
    with pytest.raises(ValueError, match=message):
        train.train_and_evaluate(config, tmp_path / "run", progress=False)
    assert not list((tmp_path / "run").glob("**/*.npz"))


def test_command_line_reports_bad_input_without_a_traceback(tmp_path, tmp_root):
    result = subprocess.run(
        _train_command(tmp_path / "nowhere", tmp_path / "run"),
        env=_env(tmp_root),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode != 0
    assert "error: `config.data.path`" in result.stderr and "Traceback" not in result.stderr


def test_two_datasets_with_corrupted_views_and_an_init_checkpoint(make_renders, stub_encoder, tmp_path):
    """Several comma-separated datasets train as one; a run starts from a trained model's params."""
    encoder = stub_encoder(channels=8)
    first, second = (
        make_renders(splits={"train": 3, "val": 1}, num_views=24),
        make_renders(splits={"train": 2}, num_views=24),
    )
    config = tiny.get_config()
    config.data.update(path=f"{first},{second}", backgrounds="mix", background_variants=2)
    config.data.background_mix.update(photo=0.0)
    config.data.corruption.update(shift=0.1, scale=0.1, photometric=True, occluder_prob=0.5, clean_prob=0.2)
    config.train.update(num_steps=2, num_refs=(4,), batch_objects=4)
    config.eval.every_steps = 1000
    start = train.train_and_evaluate(config, tmp_path / "start", progress=False, encoder=encoder)
    batches = train._open_data(config, encoder, progress=False)[0]
    assert len(batches.data.names) == 5 and batches.data.latents[0].shape[1] == 2

    config.init.checkpoint = str(tmp_path / "start")
    config.optimizer.warmup_steps = 1
    state = train.train_and_evaluate(config, tmp_path / "finetune", progress=False, encoder=encoder)
    moved = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), state.params, start.params)
    assert 0 < max(jax.tree.leaves(moved)) < 0.1  # two small steps away from the start, not a fresh init

    config.model.stem_width = 4  # grows a stem on the trained net; references from their own cache
    config.data.update(separate_references=True, reference_variants=1)
    config.data.reference_corruption.update(photometric=True)
    batches, val_set = train._open_data(config, encoder, progress=False)[:2]
    assert batches.reference_data.latents[0].shape[1] == 1
    assert [o.name for o in val_set.objects] == ["0/" + renders.open_renders(first).object_names("val")[0]]
    state = train.train_and_evaluate(config, tmp_path / "stem", progress=False, encoder=encoder)
    assert float(jnp.max(jnp.abs(state.params["stem"]["modulation"]["kernel"]))) > 0

    config.init.checkpoint = str(tmp_path / "stem")
    config.model.depth += 1  # appended blocks must start near the identity
    with pytest.raises(ValueError, match="layerscale_init"):
        train.train_and_evaluate(config, tmp_path / "deeper", progress=False, encoder=encoder)
    config.model.layerscale_init = 1e-6
    trained = predictor.load(tmp_path / "stem", encoder)
    fresh = model.init_variables(model.net_from_config(config.model), jax.random.key(1), (4, 4, 8))
    grown = model.merge_params(fresh["params"], trained.variables["params"])
    assert float(jnp.max(jnp.abs(grown[f"blocks_{config.model.depth - 1}"]["ls1"]))) <= 1e-6
    for name, block in trained.variables["params"].items():  # trained blocks keep their own gammas
        chex.assert_trees_all_equal(grown[name], block)
    latents = jax.random.normal(jax.random.key(2), (12, 4, 4, 8))
    ref_rotations = rotations.random_rotations(jax.random.key(3), (8,))

    def predicted(net, variables):
        return model.predict(net, variables, model.onboard(net, variables, latents[:8], ref_rotations), latents[8:])

    grown_net, grown_variables = model.net_from_config(config.model), {**trained.variables, "params": grown}
    chex.assert_trees_all_close(
        predicted(grown_net, grown_variables), predicted(trained.net, trained.variables), atol=1e-4
    )
    state = train.train_and_evaluate(config, tmp_path / "deeper", progress=False, encoder=encoder)
    assert f"blocks_{config.model.depth - 1}" in state.params

    config.model.embed_dim = 16
    with pytest.raises(ValueError, match="init.checkpoint"):
        train.train_and_evaluate(config, tmp_path / "other", progress=False, encoder=encoder)


SHIPPED_CONFIGS = sorted(p.stem for p in Path(configs.__file__).parent.glob("*.py") if p.stem != "__init__")


@pytest.mark.parametrize("name", SHIPPED_CONFIGS)
def test_every_config_loads_and_names_a_start_model_that_exists(name):
    config = importlib.import_module(f"effgrot_jax.configs.{name}").get_config()
    assert config.train.num_steps > 0
    init = config.get("init")
    if init is not None and init.checkpoint:  # the recipe chain stays rebuildable after models move
        # A segmenter starts from any folder holding one (a bare segmenter or a model with one).
        start_file = "segmenter.json" if name.startswith("segmenter") else "predictor.json"
        assert (Path(init.checkpoint) / start_file).is_file(), init.checkpoint


def test_detector_view_validation_is_deterministic_and_unlike_the_cache(make_renders, stub_encoder, tmp_path):
    """``config.eval.detector_views``: held-out objects on photos with jittered query boxes, encoded
    once, the same for the same seed; the training loop validates on them."""
    photo = np.random.default_rng(0).integers(0, 256, (96, 128, 3), np.uint8)
    (tmp_path / "photos").mkdir()
    cv2.imwrite(str(tmp_path / "photos" / "p.png"), photo)
    encoder = stub_encoder(channels=8)
    config = tiny.get_config()
    config.data.path = str(make_renders(splits={"train": 4, "val": 2}, num_views=24))
    config.train.update(num_steps=2, num_refs=(4,), batch_objects=4)
    config.eval.update(every_steps=2, refs=(4, 8), max_objects=2, photos=str(tmp_path / "photos"))
    cached = train._open_data(config, encoder, progress=False)[1]
    config.eval.detector_views = True
    shown, again = (train._open_data(config, encoder, progress=False)[1] for _ in range(2))
    assert [o.name for o in shown.objects] == [o.name for o in cached.objects]
    chex.assert_trees_all_equal(shown.latents, again.latents)
    for (pool, queries), (cached_pool, _) in zip(shown.latents, cached.latents):
        chex.assert_equal_shape([pool, queries, cached_pool])
        assert np.abs(pool - cached_pool).max() > 0.1  # a photo behind the views
        assert np.abs(queries - pool).max() > 0.1  # the queries' jittered boxes
    train.train_and_evaluate(config, tmp_path / "run", progress=False, encoder=encoder)
    validated = [m for m in _metrics(tmp_path / "run") if "val/acc15@8" in m]
    assert [m["step"] for m in validated] == [2]
