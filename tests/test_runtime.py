"""The XLA CPU options effgrot_jax applies: merged into the user's XLA_FLAGS, opt-out, same results."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from effgrot_jax import runtime

OPTION = next(iter(runtime.CPU_OPTIONS))

# Encodes fixed images with a random TAESD encoder and predicts their rotations with a small random
# net; prints whether XLA sent the encoder's convolutions to YNNPACK, and writes the outputs.
FORWARD = textwrap.dedent("""
    import json, sys
    import numpy as np
    import effgrot_jax
    import jax
    from effgrot_jax import encoders, model, rotations
    encoder = encoders.random_encoder("taesd", 0)
    net = model.EffGRot(embed_dim=64, depth=2, num_heads=2)
    variables = model.init_variables(net, jax.random.key(0), (8, 8, 4))
    images = np.random.default_rng(0).random((6, 64, 64, 3), np.float32)
    latents = encoders.encode(encoder, images)
    refs = model.onboard(net, variables, latents[:4], rotations.random_rotations(jax.random.key(1), (4,)))
    R = np.asarray(model.predict(net, variables, refs, latents[4:]))
    hlo = jax.jit(encoder.apply).lower(encoder.params, images[:1]).compile().as_text()
    np.savez(sys.argv[1], latents=latents, R=R)
    print(json.dumps({"ynn_convolutions": "__ynn_fusion" in hlo}))  # the encoder has no dots
""")


def test_merged_flags_append_and_keep_the_users_explicit_options():
    options = {"a_opt": "X", "b_opt": "Y"}
    assert runtime.merged_xla_flags("", options) == "--a_opt=X --b_opt=Y"
    assert runtime.merged_xla_flags(" --b_opt=mine --other ", options) == "--b_opt=mine --other --a_opt=X"
    assert runtime.merged_xla_flags("--a_opt= --b_opt", options) == "--a_opt= --b_opt"
    merged = runtime.merged_xla_flags("--c=1", options)
    assert runtime.merged_xla_flags(merged, options) == merged


def test_apply_sets_flags_unless_opted_out(monkeypatch):
    monkeypatch.setattr(runtime, "_backends_initialized", lambda: False)
    environ = {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    assert runtime.apply_cpu_options(environ)
    assert environ["XLA_FLAGS"].startswith("--xla_force_host_platform_device_count=4 ")
    assert f"--{OPTION}={runtime.CPU_OPTIONS[OPTION]}" in environ["XLA_FLAGS"]
    opted_out = {runtime.OPT_OUT_VARIABLE: "0"}
    assert not runtime.apply_cpu_options(opted_out) and "XLA_FLAGS" not in opted_out


def test_apply_after_backend_start_changes_nothing_and_warns(monkeypatch):
    monkeypatch.setattr(runtime, "_backends_initialized", lambda: True)
    environ = {}
    with pytest.warns(UserWarning, match="imported after JAX"):
        assert not runtime.apply_cpu_options(environ)
    assert environ == {}


def _forward(tmp_path, name, **env_changes):
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", runtime.OPT_OUT_VARIABLE)}
    env.update(env_changes)
    out = tmp_path / f"{name}.npz"
    done = subprocess.run(
        [sys.executable, "-c", FORWARD, str(out)], check=False, env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1]), np.load(out)


def test_options_take_effect_and_change_results_only_by_float_rounding(tmp_path):
    info_on, on = _forward(tmp_path, "on")
    info_off, off = _forward(tmp_path, "off", **{runtime.OPT_OUT_VARIABLE: "0"})
    assert not info_on["ynn_convolutions"] and info_off["ynn_convolutions"]
    scale = np.abs(off["latents"]).max()
    np.testing.assert_allclose(on["latents"], off["latents"], rtol=0, atol=1e-5 * scale)
    np.testing.assert_allclose(on["R"], off["R"], rtol=0, atol=1e-4)
