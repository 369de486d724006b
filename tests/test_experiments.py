"""Smoke tests of experiments/: every script end to end on a tiny dataset and a tiny model,
writing into a temporary copy of RESULTS.md."""

from __future__ import annotations

import dataclasses
import importlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import chex
import cv2
import jax
import numpy as np
import pytest
import trimesh
from conftest import write_renders

from data_gen import api as data_gen_api
from data_gen.__main__ import parser, settings_from_args
from data_gen.meshes import find_meshes
from effgrot_jax import adapt, checkpoint, inplane, predictor, protocol, rotations, segmenter
from effgrot_jax.datasets.types import ObjectViews

EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"
sys.path.insert(0, str(EXPERIMENTS))
common = importlib.import_module("common")


def script(name: str):
    return importlib.import_module(name)


@pytest.fixture(scope="session")
def workspace(tmp_path_factory):
    root = tmp_path_factory.mktemp("experiments")
    results = root / "RESULTS.md"
    shutil.copy(EXPERIMENTS / "RESULTS.md", results)
    return {
        "train": write_renders(root / "train", {"train": 4, "val": 1}, num_views=24, size=32),
        "test": write_renders(root / "test", {"test": 2}, num_views=24, size=32, seed=1),
        "runs": root / "runs",
        "results": results,
        "figures": root / "figures",
    }


def outputs(ws) -> list[str]:
    return ["--results", str(ws["results"]), "--figures", str(ws["figures"])]


def run_args(ws, steps: int = 1) -> list[str]:
    return [
        "--data",
        str(ws["train"]),
        "--test-data",
        str(ws["test"]),
        "--steps",
        str(steps),
        "--base-config",
        "tiny",
        "--runs",
        str(ws["runs"]),
        "--test-refs",
        "4,8",
        *outputs(ws),
    ]


def section_tables(ws, name: str) -> list[list[list[str]]]:
    return common.parse_markdown_tables(common.read_section(ws["results"], name))


@pytest.fixture(scope="session")
def trained(workspace):
    """The {4, 8} ablation run, trained by train_k_ablation.py for one step: the checkpoint of the other tests."""
    script("train_k_ablation").main([*run_args(workspace), "--train-refs", "4,8"])
    return workspace["runs"] / "ablation_refs4-8_s1"


# ----------------------------------------------------------------------------- RESULTS.md


def test_write_section_rewrites_only_its_section(tmp_path):
    path = tmp_path / "RESULTS.md"
    path.write_text("# title\n\nkeep this\n\n<!-- begin b -->\nold b\n<!-- end b -->\n\ntail\n")
    common.write_section(path, "a", "Section A", "first", "python experiments/a.py")
    common.write_section(
        path, "a", "Section A", "| x | y |\n| --- | --- |\n| 1 | 2.5 |", "python experiments/a.py --n 2"
    )
    common.write_section(path, "b", "Section B", "new b", "python experiments/b.py")
    text = path.read_text()
    assert text.count("<!-- begin a -->") == 1 and text.count("<!-- end a -->") == 1
    assert "first" not in text and "old b" not in text and "new b" in text
    assert text.startswith("# title\n\nkeep this\n\n<!-- begin b -->") and "\ntail\n" in text
    assert "Command: `python experiments/a.py --n 2`" in common.read_section(path, "a")
    assert common.parse_markdown_tables(common.read_section(path, "a")) == [[["x", "y"], ["1", "2.5"]]]
    with pytest.raises(ValueError, match="not found"):
        common.read_section(path, "c")


def test_real_results_file_has_every_section():
    for name in (
        "refs_table",
        "train_k_ablation",
        "pose_aug_ablation",
        "encoders_table",
        "runtime_table",
        "fig_sphere",
        "fig_attention",
        "fig_separation",
        "fig_threshold",
        "generalisation",
        "mask_ceiling",
        "segmenter_iou",
    ):
        assert (EXPERIMENTS / f"{name}.py").is_file()
        common.read_section(EXPERIMENTS / "RESULTS.md", name)


# ----------------------------------------------------------------------------- runs and tables


def test_train_k_ablation_table_and_reuse(workspace, trained, monkeypatch):
    ((header, *rows),) = section_tables(workspace, "train_k_ablation")
    assert header == ["train K", "Acc@15, K=4", "Acc@15, K=8", "median err (deg), K=4", "median err (deg), K=8"]
    assert [r[0] for r in rows] == ["{4, 8}", "nearest-reference oracle", "latent nearest neighbour"]
    values = np.array([[float(c) for c in r[1:]] for r in rows])
    assert np.all((values[:, :2] >= 0) & (values[:, :2] <= 100)) and np.all(
        (values[:, 2:] >= 0) & (values[:, 2:] <= 180)
    )
    assert checkpoint.latest_step(trained) == 1

    from effgrot_jax import train

    def no_training(*_, **__):
        raise AssertionError("a finished run must be reused, not retrained")

    monkeypatch.setattr(train, "train_and_evaluate", no_training)
    script("train_k_ablation").main([*run_args(workspace), "--train-refs", "4,8"])


def test_run_folder_of_another_config_is_an_error(workspace, trained):
    config = common.experiment_config("tiny", str(workspace["train"]), 1, {"train.num_refs": (4,)})
    with pytest.raises(ValueError, match="another config.*train.num_refs"):
        common.train_or_reuse(config, trained)
    with pytest.raises(ValueError, match="--base-config"):
        common.experiment_config("huge", str(workspace["train"]), 1, {})


def test_pose_aug_ablation(workspace, trained):
    runs = script("pose_aug_ablation").main([*run_args(workspace), "--train-refs", "4,8"])
    assert Path(runs["with"]["workdir"]) == trained
    assert Path(runs["without"]["workdir"]).name == "ablation_refs4-8_noaug_s1"
    ((header, *rows),) = section_tables(workspace, "pose_aug_ablation")
    assert [r[0] for r in rows] == ["without", "with"] and len(header) == 5


def test_encoders_table_trains_or_reuses_each_encoder(workspace, trained):
    runs = script("encoders_table").main([*run_args(workspace), "--train-refs", "4,8", "--encoders", "taesd"])
    assert Path(runs["taesd"]["workdir"]) == trained  # tiny's own encoder: the shared run
    ((header, row),) = section_tables(workspace, "encoders_table")
    assert row[0] == "TAESD (SD1.5 distilled), 1.22 M" and len(row) == len(header) == 5


def test_encoders_table_marks_missing_weights(workspace, tmp_path, monkeypatch):
    monkeypatch.setenv("EFFGROT_WEIGHTS_DIR", str(tmp_path / "empty"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    args = [a if a != "tiny" else "cpu" for a in run_args(workspace)]
    args[args.index("--runs") + 1] = str(tmp_path / "runs")
    assert script("encoders_table").main([*args, "--encoders", "taesd,sdvae"]) == {}
    assert not (tmp_path / "runs").exists()
    ((_, *rows),) = section_tables(workspace, "encoders_table")
    assert [r[1] for r in rows] == [script("encoders_table").NOT_RUN] * 2


def test_refs_table(workspace, trained, tmp_path):
    out = tmp_path / "results.json"
    results = script("refs_table").main(
        [
            "--checkpoint",
            str(trained),
            "--data",
            str(workspace["test"]),
            "--refs",
            "4,8",
            "--out-json",
            str(out),
            *outputs(workspace),
        ]
    )
    assert json.loads(out.read_text())["objects"] == 2
    acc15, detail = section_tables(workspace, "refs_table")
    assert acc15[0] == ["method", "K=4", "K=8"] and len(acc15) == 4 and len(detail) == 1 + 2 * 3
    oracle = [float(c) for c in acc15[1][1:]]
    np.testing.assert_allclose(oracle, [results["refs"][k]["oracle"]["acc15"] for k in ("4", "8")], atol=0.051)


def test_fig_threshold(workspace, trained):
    script("fig_threshold").main(
        ["--checkpoint", str(trained), "--data", str(workspace["test"]), "--refs", "4,8", *outputs(workspace)]
    )
    assert (workspace["figures"] / "accuracy_vs_threshold.png").stat().st_size > 0
    ((header, *rows),) = section_tables(workspace, "fig_threshold")
    assert header[2:] == ["Acc@5", "Acc@10", "Acc@15", "Acc@20", "Acc@25", "Acc@30"] and len(rows) == 4
    for row in rows:
        values = [float(c) for c in row[2:]]
        assert values == sorted(values)  # accuracy cannot fall as the threshold grows


def test_trust_scores_onboard_as_the_model_does_and_cache_by_policy(workspace, trained, tmp_path):
    flagged_model = tmp_path / "flagged"  # the trained run with a flag threshold of its own
    predictor.main(["configure", str(trained), str(flagged_model), "--flag-threshold", "50"])
    args = ["--checkpoint", str(flagged_model), "--data", str(workspace["test"]), "--refs", "4,8", "--hole", "0"]
    args += ["--cache", str(tmp_path / "cache"), *outputs(workspace)]
    never, always = (script("trust_scores").main([*args, "--inplane-aug", p]) for p in ("never", "always"))
    assert len(list((tmp_path / "cache" / workspace["test"].name).glob("*_refs-never_*.npz"))) == 2
    assert len(list((tmp_path / "cache" / workspace["test"].name).glob("*_refs-always_adapt0_*.npz"))) == 2
    name = next(iter(never["per_object"]))
    plain, rolled = never["per_object"][name]["fps4"], always["per_object"][name]["fps4"]
    chex.assert_equal_shape([plain["error"], rolled["error"], rolled["attention_spread_deg"]])
    assert not np.allclose(plain["attention_entropy"], rolled["attention_entropy"])  # over 20 references, not 4
    again = script("trust_scores").main([*args, "--inplane-aug", "always"])  # read back from the cache
    np.testing.assert_array_equal(again["per_object"][name]["fps4"]["error"], rolled["error"])
    # an adapting model's scores are its own, not read back from the unadapted ones
    adapting = tmp_path / "adapting"
    predictor.main(["configure", str(flagged_model), str(adapting), "--adapt-steps", "1"])
    script("trust_scores").main([*args, "--inplane-aug", "never", "--checkpoint", str(adapting)])
    assert len(list((tmp_path / "cache" / workspace["test"].name).glob("*_refs-never_adapt1-3e-05_*.npz"))) == 2
    # the cache is the model's: its digest, not its settings or folder, decides (configure kept the net)
    claim = json.loads((tmp_path / "cache" / "model.json").read_text())
    assert claim["model"] == common.model_digest(predictor.load(adapting))
    (tmp_path / "cache" / "model.json").write_text(json.dumps({**claim, "model": "0" * 64}))
    with pytest.raises(ValueError, match="holds the scores of another model"):
        script("trust_scores").main(args)
    section = common.read_section(workspace["results"], "trust_scores_flagged_test")
    assert "in-plane policy `always`" in section
    ((header, *rows),) = common.parse_markdown_tables(section)
    flagged = [row for row in rows if row[0].endswith("the model's flag")]
    assert len(flagged) == 1 + 2 and {row[2] for row in flagged} == {"50"}


def test_trust_scores_pool_the_calibration_objects_of_several_folders(workspace, trained, tmp_path):
    twin = tmp_path / "twin"  # the same objects under another folder name
    twin.symlink_to(workspace["test"], target_is_directory=True)
    args = ["--checkpoint", str(trained), "--refs", "4,8", "--hole", "0", "--cache", str(tmp_path / "cache")]
    args += ["--calibration-objects", "1", *outputs(workspace)]
    single = script("trust_scores").main([*args, "--data", str(workspace["test"])])
    both = script("trust_scores").main([*args, "--data", f"{workspace['test']},{twin}"])
    assert {key.split("/")[0] for key in both["per_object"]} == {workspace["test"].name, "twin"}
    assert sorted(p.name for p in (tmp_path / "cache").iterdir() if p.is_dir()) == sorted(
        [workspace["test"].name, "twin"]
    )
    # Twice the same calibration objects choose the same thresholds as once.
    assert both["thresholds"] == pytest.approx(single["thresholds"])
    section = common.read_section(workspace["results"], f"trust_scores_{trained.name}_{workspace['test'].name}+twin")
    ((header, *rows),) = common.parse_markdown_tables(section)
    flagged = [row[1] for row in rows if row[0].endswith("the model's flag")]
    assert flagged == [f"{workspace['test'].name}: {c}" for c in ("all", "fps4", "fps8")] + [
        f"twin: {c}" for c in ("all", "fps4", "fps8")
    ] + ["all data: all"]
    with pytest.raises(ValueError, match="distinct names"):
        script("trust_scores").main([*args, "--data", f"{workspace['test']},{workspace['test']}"])
    with pytest.raises(ValueError, match="do not exist"):
        script("trust_scores").main([*args, "--data", f"{workspace['test']},{tmp_path / 'nowhere'}"])


def test_accuracy_curve_averages_objects():
    fig_threshold = script("fig_threshold")
    errors = {"a": {"model": np.array([1.0, 20.0])}, "b": {"model": np.array([1.0, 1.0, 1.0, 40.0])}}
    np.testing.assert_allclose(fig_threshold.accuracy_curve(errors, "model", [0.5, 10.0, 30.0]), [0.0, 62.5, 87.5])


# ----------------------------------------------------------------------------- live renders and figures


def test_view_rotations_look_from_the_given_angles():
    from effgrot_jax import viz

    R, t = data_gen_api.look_at_views([0.0, 90.0, 200.0], [20.0, -10.0, 75.0], 3.0)
    azimuth, elevation = viz.azimuth_elevation(viz.viewpoints(R))
    np.testing.assert_allclose(np.mod(azimuth, 360.0), [0.0, 90.0, 200.0], atol=1e-9)
    np.testing.assert_allclose(elevation, [20.0, -10.0, 75.0], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 3.0)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-12)


def test_render_at_crops_the_object():
    views = common.render_at(common.unseen_objects(1)[0], [0.0, 120.0], [20.0, 40.0], 32, np.random.default_rng(0))
    chex.assert_shape(views.images, (2, 32, 32, 3))
    assert views.images.dtype == np.uint8
    lit = (views.images.max(axis=-1) > 0).mean(axis=(1, 2))
    assert np.all(lit > 0.2) and np.all(lit < 0.95)  # the object fills the crop, with a margin
    assert not np.array_equal(views.images[0], views.images[1])


def test_fig_sphere(workspace, trained):
    script("fig_sphere").main(["--checkpoint", str(trained), "--objects", "1", *outputs(workspace)])
    for layout in "ABCD":
        assert (workspace["figures"] / f"sphere_{layout}_object0.png").stat().st_size > 0
    ((header, *rows),) = section_tables(workspace, "fig_sphere")
    assert [r[0][0] for r in rows] == list("ABCD")
    oracle_median = {r[0][0]: float(r[header.index("oracle median err (deg)")]) for r in rows}
    assert oracle_median["A"] == pytest.approx(18.0, abs=0.1)  # queries halfway between refs 36 deg apart
    assert oracle_median["B"] == pytest.approx(7.5, abs=0.1)
    assert oracle_median["D"] > 60.0  # outside the coverage


def test_fig_attention(workspace, trained):
    out = script("fig_attention").main(["--checkpoint", str(trained), *outputs(workspace)])
    chex.assert_shape(out["attention"], (16,))
    np.testing.assert_allclose(out["attention"].sum(), 1.0, rtol=1e-5)
    assert np.all(out["distances"] > 0) and np.all(out["distances"] < 180)
    assert (workspace["figures"] / "attention.png").stat().st_size > 0
    ((header, *rows),) = section_tables(workspace, "fig_attention")
    assert len(rows) == 16 and [float(r[-1]) for r in rows] == sorted((float(r[-1]) for r in rows), reverse=True)


def test_fig_separation(workspace, trained):
    errors = script("fig_separation").main(
        [
            "--checkpoint",
            str(trained),
            "--objects",
            "1",
            "--query-azimuths",
            "2",
            "--separations",
            "10,40",
            *outputs(workspace),
        ]
    )
    chex.assert_shape(errors, (1, 2, 2))
    assert np.all((errors >= 0) & (errors <= 180))
    assert (workspace["figures"] / "error_vs_separation.png").stat().st_size > 0
    ((header, *rows),) = section_tables(workspace, "fig_separation")
    assert [r[0] for r in rows] == ["10", "40"] and [float(r[-1]) for r in rows] == [10.0, 40.0]


# ----------------------------------------------------------------------------- runtime


def test_runtime_table_from_saved_benchmark_lines(workspace, tmp_path):
    lines = tmp_path / "bench.jsonl"
    records = [
        {"encoder": "taesd", "refs": k, "queries": q, "ms_per_query": 5.0 + k / 16 - q / 30, "peak_mem_mb": 200.0 + k}
        for k in (16, 64)
        for q in (1, 30)
    ]
    lines.write_text("benchmark: random weights\n" + "".join(json.dumps(r) + "\n" for r in records))
    script("runtime_table").main(["--from-json", str(lines), *outputs(workspace)])
    assert (workspace["figures"] / "runtime_vs_refs.png").stat().st_size > 0
    ((header, *rows),) = section_tables(workspace, "runtime_table")
    assert header[:5] == ["encoder", "queries", "K", "ms per query", "peak memory (MB)"] and len(rows) == 4
    assert [float(r[4]) for r in rows] == [216.0, 264.0, 216.0, 264.0]


def test_runtime_table_rejects_incomplete_records(tmp_path):
    runtime_table = script("runtime_table")
    with pytest.raises(ValueError, match="lacks"):
        runtime_table.parse_records(['{"encoder": "taesd", "refs": 16}'])
    with pytest.raises(ValueError, match="no JSON"):
        runtime_table.parse_records(["nothing here"])


def test_runtime_table_runs_one_benchmark_process_per_setting(workspace, monkeypatch):
    runtime_table = script("runtime_table")
    commands = []

    def fake_run(command, **_):
        commands.append(command)
        k, q = int(command[command.index("--refs") + 1]), int(command[command.index("--queries") + 1])
        line = json.dumps(
            {
                "encoder": command[command.index("--encoder") + 1],
                "refs": k,
                "queries": q,
                "ms_per_query": 1.0,
                "peak_mem_mb": 100.0 + k,
                "device": "cpu",
            }
        )
        return runtime_table.subprocess.CompletedProcess(command, 0, stdout=line + "\n", stderr="")

    monkeypatch.setattr(runtime_table.subprocess, "run", fake_run)
    records = runtime_table.main(
        [
            "--encoders",
            "taesd,taef2",
            "--refs",
            "16,64",
            "--queries",
            "1",
            "--benchmark-args",
            "--repeats 20",
            *outputs(workspace),
        ]
    )
    assert len(commands) == 4 and all(c[1:3] == ["-m", "effgrot_jax.benchmark"] and "--json" in c for c in commands)
    assert commands[0][-2:] == ["--repeats", "20"]
    assert [(r["encoder"], r["refs"]) for r in records] == [("taef2", 16), ("taef2", 64), ("taesd", 16), ("taesd", 64)]
    ((header, *rows),) = section_tables(workspace, "runtime_table")
    assert header[-1] == "device" and [r[-1] for r in rows] == ["cpu"] * 4


# ----------------------------------------------------------------------------- dev meshes


_TETRA = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nvn 0 1 0\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
_LINK_URDF = """<robot name="r"><material name="Red"><color rgba="1 0 0 1"/></material>
  <link name="base"><visual><geometry><mesh filename="package://meshes/visual/{base}"/></geometry>
    <material name="Red"/></visual></link>
  <link name="tip"><visual><origin xyz="0 0 1" rpy="0 0 0"/>
    <geometry><mesh filename="package://meshes/visual/{tip}" scale="2 2 2"/></geometry></visual></link>
  <joint name="j" type="revolute"><origin xyz="0 0 3" rpy="0 0 0"/><parent link="base"/><child link="tip"/></joint>
  <transmission><joint name="j"/></transmission></robot>"""


def _fake_pybullet_data(root: Path) -> Path:
    """A pybullet_data folder with tetrahedra in every place dev_meshes.py reads."""
    data = root / "pybullet_data"
    dev_meshes = script("dev_meshes")
    for i in dev_meshes.RANDOM_URDF_IDS:
        (data / f"random_urdfs/{i}").mkdir(parents=True)
        (data / f"random_urdfs/{i}/{i}.obj").write_text(_TETRA)
    for member in ("bunny.obj", "teddy2_VHACD_CHs.obj", "lego/lego.obj"):
        (data / member).parent.mkdir(parents=True, exist_ok=True)
        (data / member).write_text(("mtllib lego.mtl\n" if "lego" in member else "") + _TETRA)  # lego.mtl is missing
    (data / "torus").mkdir()
    (data / "torus/torus_textured.obj").write_text(
        "mtllib torus_textured.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nvt 0 0\nvt 1 0\nvt 0 1\nusemtl m\n"
        "f 1/1 3/3 2/2\nf 1/1 2/2 4/3\nf 1/1 4/3 3/3\nf 2/2 3/3 4/1\n"
    )
    (data / "torus/torus_textured.mtl").write_text("newmtl m\nKd 1 1 1\nmap_Kd ../cube.png\n")
    cv2.imwrite(str(data / "cube.png"), np.full((8, 8, 3), (0, 0, 255), np.uint8))  # red (BGR)
    for robot, urdf, suffix in (("franka_panda", "panda.urdf", "obj"), ("xarm", "xarm6_with_gripper.urdf", "stl")):
        visual = data / robot / "meshes/visual"
        visual.mkdir(parents=True)
        for name in ("base", "tip"):
            trimesh.creation.box().export(visual / f"{name}.{suffix}")
        (data / robot / urdf).write_text(_LINK_URDF.format(base=f"base.{suffix}", tip=f"tip.{suffix}"))
    return data


def test_dev_meshes_extracts_z_up_meshes_and_one_mesh_per_robot(tmp_path):
    dev_meshes = script("dev_meshes")
    data = _fake_pybullet_data(tmp_path / "fake")
    assert dev_meshes.main(["--cache", str(tmp_path / "cache"), "--pybullet-data", str(data), "--no-render"]) == 0
    out = tmp_path / "cache/dev_meshes/meshes"
    names = [name for name, _ in find_meshes(out)]
    assert len(names) == 56 and "franka_panda" in names and "xarm6" in names and "torus_textured" in names
    bunny = trimesh.load(out / "bunny.obj", process=False)
    np.testing.assert_allclose(
        sorted(map(tuple, bunny.vertices)), sorted([(0, 0, 0), (1, 0, 0), (0, 0, 1), (0, -1, 0)]), atol=1e-6
    )  # y-up file turned z-up: (x, y, z) -> (x, -z, y)
    untouched = trimesh.load(out / "random_urdfs/500.obj", process=False)
    np.testing.assert_allclose(np.ptp(untouched.vertices, axis=0), 1.0)
    assert "map_Kd cube.png" in (out / "torus_textured.mtl").read_text() and (out / "cube.png").is_file()
    torus = trimesh.load(out / "torus_textured.obj", force="scene").dump()[0]
    assert torus.visual.kind == "texture"
    for robot in ("franka_panda", "xarm6"):
        parts = trimesh.load(out / f"{robot}.glb", force="scene").dump()
        assert len(parts) == 2
        bounds = np.stack([p.bounds for p in parts])
        # base: unit box at the origin; tip: box x2 at the joint (z = 3) plus its visual origin (z = 1)
        np.testing.assert_allclose(sorted(b[:, 2].mean() for b in bounds), [0.0, 4.0], atol=1e-5)
        np.testing.assert_allclose(sorted(np.ptp(b[:, 0]) for b in bounds), [1.0, 2.0], atol=1e-5)
    sources = json.loads((tmp_path / "cache/dev_meshes/sources.json").read_text())
    assert len(sources["meshes"]) == 56
    mtime = (out / "bunny.obj").stat().st_mtime_ns
    assert dev_meshes.main(["--cache", str(tmp_path / "cache"), "--pybullet-data", str(data), "--no-render"]) == 0
    assert (out / "bunny.obj").stat().st_mtime_ns == mtime  # a rerun skips what exists


def test_dev_meshes_offline_without_a_cached_download_is_a_clear_error(tmp_path, monkeypatch, capsys):
    dev_meshes = script("dev_meshes")
    monkeypatch.setattr(
        dev_meshes.subprocess,
        "run",
        lambda *a, **k: subprocess.CompletedProcess(
            a, 1, "", "ERROR: Could not find a version that satisfies the requirement pybullet==3.2.7"
        ),
    )
    assert dev_meshes.main(["--cache", str(tmp_path), "--no-render"]) == 2
    message = capsys.readouterr().err
    assert "no wheel or sdist is cached" in message and str(tmp_path / "dev_meshes/download") in message


def test_generalisation_runs_every_condition_and_writes_its_table(workspace, trained, tmp_path):
    root = tmp_path / "data"
    root.mkdir()
    for name in ("procedural_test", "procedural_sphere_test", "dev_meshes_tabletop"):
        (root / name).symlink_to(workspace["test"])
    readme = tmp_path / "README.md"
    readme.write_text("# x\n")
    results = script("generalisation").main(
        [
            "--checkpoint",
            str(trained),
            "--data-root",
            str(root),
            "--refs",
            "4,8",
            "--readme",
            str(readme),
            *outputs(workspace),
        ]
    )
    assert list(results) == [c.label for c in script("generalisation").CONDITIONS]
    black, photos = results["procedural, tabletop, black"], results["procedural, tabletop, photos, jittered queries"]
    # the same views and references: the oracle only sees rotations, the model sees other pixels
    assert black["refs"]["4"]["oracle"] == photos["refs"]["4"]["oracle"]
    assert black["refs"]["4"]["model"] != photos["refs"]["4"]["model"]
    (table,) = section_tables(workspace, "generalisation")
    assert len(table) == 1 + len(results) and table[0][0] == "condition"
    assert common.read_section(readme, "generalisation")
    # Another estimate is written beside the model's own section, not over it.
    only = ["--only", "procedural, tabletop, black", "--estimate", "checked_regression"]
    script("generalisation").main(
        ["--checkpoint", str(trained), "--data-root", str(root), "--refs", "4", *only, *outputs(workspace)]
    )
    assert section_tables(workspace, "generalisation") == [table]
    (other,) = section_tables(workspace, "generalisation_estimate_checked_regression")
    assert len(other) == 2
    on_black = ["--only", "procedural, tabletop, photos", "--references-on-black"]  # a section of its own too
    script("generalisation").main(
        ["--checkpoint", str(trained), "--data-root", str(root), "--refs", "4", *on_black, *outputs(workspace)]
    )
    (from_mesh,) = section_tables(workspace, "generalisation_references_on_black")
    assert len(from_mesh) == 2 and from_mesh[1][0] == "procedural, tabletop, photos, jittered queries"
    copying = ["--only", "procedural, tabletop, photos", "--adapt-steps", "1", "--adapt-query-views", "2"]
    script("generalisation").main(
        ["--checkpoint", str(trained), "--data-root", str(root), "--refs", "4", *copying, *outputs(workspace)]
    )
    (copied,) = section_tables(workspace, "generalisation_adapt_1_adapt_query_views_2")
    assert len(copied) == 2 and copied[1][0] == "procedural, tabletop, photos, jittered queries"
    rendered = ["--checkpoint", str(trained), "--data-root", str(root), "--refs", "4", "--adapt-steps", "1"]
    with pytest.raises(ValueError, match="dev_meshes_tabletop_extra is missing"):
        script("generalisation").main([*rendered, "--extra-views", "--only", "dev meshes, tabletop, black"])
    (root / "dev_meshes_tabletop_extra").symlink_to(workspace["test"])  # other renders of the same objects
    with pytest.raises(SystemExit):  # an N is >= 1; no N is all of them
        script("generalisation").main([*rendered, "--extra-views", "0", "--only", "dev meshes, tabletop, black"])
    with pytest.raises(ValueError, match="--extra-views 10000: .* has .* other renders"):
        script("generalisation").main([*rendered, "--extra-views", "10000", "--only", "dev meshes, tabletop, black"])
    script("generalisation").main(
        [*rendered, "--extra-views", "3", "--only", "dev meshes, tabletop, black", *outputs(workspace)]
    )
    (adapted,) = section_tables(workspace, "generalisation_adapt_1_extra_views_3")
    assert len(adapted) == 2 and adapted[1][0] == "dev meshes, tabletop, black"
    assert section_tables(workspace, "generalisation") == [table]


def test_view_digests_tell_which_objects_renders_differ():
    rng = np.random.default_rng(0)
    views = [
        ObjectViews(
            f"o{i}", rng.integers(0, 256, (3, 8, 8, 3), np.uint8), np.stack([np.eye(3, dtype=np.float32)] * 3), None
        )
        for i in range(2)
    ]
    digests = script("generalisation").view_digests(views, None)
    assert list(digests) == ["o0", "o1"] and digests["o0"] != digests["o1"]
    changed = views[1].images.copy()
    changed[0, 0, 0, 0] ^= 1
    again = script("generalisation").view_digests([views[0], views[1]._replace(images=changed)], None)
    assert again["o0"] == digests["o0"] and again["o1"] != digests["o1"]
    extra = {v.name: v for v in views}
    with_extra = script("generalisation").view_digests(views, extra)
    assert with_extra["o0"] != digests["o0"]  # the other renders it adapts on count too


def test_generalisation_adapts_on_the_first_extra_views_asked_for():
    views = ObjectViews(
        "brick",
        np.arange(5)[:, None, None, None] * np.ones((5, 4, 4, 3), np.uint8),
        np.stack([np.eye(3)] * 5),
        np.zeros((5, 4, 4), bool),
    )
    first = script("generalisation").first_views(views, 2)
    np.testing.assert_array_equal(first.images[:, 0, 0, 0], [0, 1])
    chex.assert_shape([first.rotations, first.masks], [(2, 3, 3), (2, 4, 4)])
    assert first.query_images is None
    chex.assert_trees_all_equal(script("generalisation").first_views(views, None), views)


def test_every_condition_has_other_renders_that_a_command_makes():
    gen, dev = script("generalisation"), script("dev_meshes")
    for condition in gen.CONDITIONS:
        extra = gen.EXTRA_VIEWS[condition.data]
        assert extra in gen.TEST_SETS or extra in dev.EXTRA_RENDERS
    for name in ("procedural_test", "procedural_sphere_test"):
        test_set, other = (
            parser().parse_args(["render", "--out", "x", *gen.TEST_SETS[n]]) for n in (name, f"{name}_extra")
        )
        assert other.seed == test_set.seed  # the same objects
        test_set, other = (dataclasses.asdict(settings_from_args(args)) for args in (test_set, other))
        assert (other.pop("views"), other.pop("view_seed")) == (256, 5)
        assert (test_set.pop("views"), test_set.pop("view_seed")) == (150, None)
        assert other == test_set  # seen alike otherwise


ABOUT_Z = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}  # a models_info.json entry


def resumed_run_args(workspace, trained, tmp_path, refs: str) -> tuple[list[str], Path]:
    """generalisation.py's arguments for the tabletop black condition with ``--out-json`` and ``--resume``."""
    root = tmp_path / "data"
    root.mkdir()
    (root / "procedural_test").symlink_to(workspace["test"])
    out = tmp_path / "general.json"
    args = ["--checkpoint", str(trained), "--data-root", str(root), "--refs", refs, "--out-json", str(out)]
    return [*args, "--only", "procedural, tabletop, black", "--resume", *outputs(workspace)], out


def copied_test_set(workspace, tmp_path) -> Path:
    """The tabletop test set of :func:`resumed_run_args` as a copy, so that a models_info.json written into
    it stays in the test."""
    test_set = tmp_path / "data" / "procedural_test"
    test_set.unlink()
    shutil.copytree(workspace["test"], test_set)
    return test_set


def test_generalisation_resumes_the_conditions_it_saved_and_only_for_the_same_settings(
    workspace, trained, tmp_path, monkeypatch
):
    args, out = resumed_run_args(workspace, trained, tmp_path, "4")
    first = script("generalisation").main(args)
    saved = json.loads(out.read_text())
    assert saved["conditions"] == first and saved["settings"]["refs"] == [4]
    assert saved["paths"]["checkpoint"] == str(Path(trained).resolve())  # where, beside the settings it resumes by

    def no_evaluation(*_, **__):
        raise AssertionError("a saved condition was evaluated again")

    monkeypatch.setattr(script("generalisation").protocol, "per_query_errors", no_evaluation)
    assert script("generalisation").main(args) == first
    exported = tmp_path / "exported"  # the same model in another folder (another machine, a shipped copy)
    predictor.load(trained).save(exported)
    assert script("generalisation").main([str(exported) if a == str(trained) else a for a in args]) == first
    seg = segmenter.Segmenter((4, 8), segmenter.init_variables(jax.random.key(0), (4, 8), 32))
    predictor.load(trained).with_segmenter(seg).save(segmented := tmp_path / "segmented")
    with pytest.raises(ValueError, match=r"other settings \(model\)"):
        script("generalisation").main([str(segmented) if a == str(trained) else a for a in args])
    with pytest.raises(ValueError, match=r"other settings \(seed\)"):
        script("generalisation").main([*args, "--seed", "1"])
    with pytest.raises(ValueError, match=r"other settings \(adapt_learning_rate\)"):
        script("generalisation").main([*args, "--adapt-learning-rate", "1e-4"])
    with pytest.raises(ValueError, match="give it"):
        script("generalisation").main([a for a in args if a not in ("--out-json", str(out))])


def test_generalisation_scores_symmetric_objects_and_recomputes_when_their_symmetries_change(
    workspace, trained, tmp_path, monkeypatch
):
    generalisation = script("generalisation")
    args, out = resumed_run_args(workspace, trained, tmp_path, "4")
    test_set = copied_test_set(workspace, tmp_path)
    plain = generalisation.main(args)["procedural, tabletop, black"]
    assert plain["symmetries"] is None and not any(o["symmetric"] for o in plain["refs"]["4"]["per_object"].values())
    assert set(plain["view_digests"]) == set(plain["refs"]["4"]["per_object"])  # each scored object's renders
    first = generalisation.renders.open_renders(test_set).object_names("test")[0]
    (test_set / "models_info.json").write_text(json.dumps({first: ABOUT_Z}))
    aware = generalisation.main(args)["procedural, tabletop, black"]  # computed again, with the symmetries
    entry = aware["refs"]["4"]
    assert aware["symmetries"] is not None and entry["per_object"][first]["symmetric"]
    assert entry["model"] == plain["refs"]["4"]["model"]  # the plain error does not change
    assert entry["symmetry_aware"]["latent_nn"]["acc15"] >= entry["latent_nn"]["acc15"]
    ((header, row),) = section_tables(workspace, "generalisation")
    assert row[header.index("symmetry-aware model Acc@15")] == f"{entry['symmetry_aware']['model']['acc15']:.1f}"

    def no_evaluation(*_, **__):
        raise AssertionError("a saved condition was evaluated again")

    monkeypatch.setattr(generalisation.protocol, "per_query_errors", no_evaluation)
    assert generalisation.main(args)["procedural, tabletop, black"] == aware
    with pytest.raises(ValueError, match=r"other settings \(onboard_symmetries\)"):
        generalisation.main([*args, "--onboard-symmetries"])
    monkeypatch.undo()
    onboarded = generalisation.main([*args, "--onboard-symmetries", "--out-json", str(out.with_name("sym.json"))])
    entry = onboarded["procedural, tabletop, black"]["refs"]["4"]
    assert entry["symmetry_aware"]["oracle"] == aware["refs"]["4"]["symmetry_aware"]["oracle"]
    assert len(section_tables(workspace, "generalisation_onboard_symmetries")) == 1


def test_generalisation_merges_rows_run_side_by_side_into_one_file(workspace, trained, tmp_path, monkeypatch):
    generalisation = script("generalisation")
    args, out = resumed_run_args(workspace, trained, tmp_path, "4")
    (tmp_path / "data" / "procedural_sphere_test").symlink_to(workspace["test"])
    black = ["--only", "procedural, tabletop, black; whole sphere, roll +-30, black"]
    sides = {}
    for label in ("procedural, tabletop, black", "procedural, whole sphere, roll +-30, black"):
        side = tmp_path / f"{len(sides)}.json"
        sides[label] = generalisation.main([*args, "--out-json", str(side), "--only", label])[label]

    def no_evaluation(*_, **__):
        raise AssertionError("a merged condition was evaluated again")

    monkeypatch.setattr(generalisation.protocol, "per_query_errors", no_evaluation)
    merge = ["--merge", *(str(tmp_path / f"{i}.json") for i in range(2))]
    assert generalisation.main([*args, *black, *merge]) == sides
    assert json.loads(out.read_text())["conditions"] == sides
    assert generalisation.main([*args, *black, *merge]) == sides  # resumed and merged: the same rows agree
    with pytest.raises(ValueError, match="not found: nowhere.json"):
        generalisation.main([*args, "--merge", "nowhere.json"])
    elsewhere = ["--out-json", str(tmp_path / "new.json")]  # so that the merge file is the one compared
    with pytest.raises(ValueError, match=r"0.json. holds results of other settings \(seed\)"):
        generalisation.main([*args, *elsewhere, "--seed", "1", "--merge", str(tmp_path / "0.json")])
    altered = json.loads((tmp_path / "0.json").read_text())
    altered["conditions"]["procedural, tabletop, black"]["objects"] += 1
    (tmp_path / "other.json").write_text(json.dumps(altered))
    with pytest.raises(ValueError, match="finished in two of"):
        generalisation.main([*args, "--merge", str(tmp_path / "0.json"), str(tmp_path / "other.json")])


def test_compare_results_pairs_the_objects_both_files_scored(tmp_path, capsys):
    def errors(values: dict) -> dict:
        return {
            k: {name: {m: np.asarray(e, np.float64) for m in protocol.METHODS} for name, e in v.items()}
            for k, v in values.items()
        }

    label = "procedural, tabletop, black"
    first = {
        "settings": {},
        "conditions": {label: {"refs": protocol.summarize(errors({4: {"a": [1, 20], "b": [30, 40], "c": [1, 1]}}))}},
    }
    second = {"settings": {}, "conditions": {}, "unfinished": {label: errors({4: {"a": [1, 2], "b": [30, 50]}})}}
    for name, record in (("first.json", first), ("second.json", second)):
        (tmp_path / name).write_text(json.dumps(record, default=lambda a: a.tolist()))
    paths = [str(tmp_path / "first.json"), str(tmp_path / "second.json")]
    rows = script("compare_results").main([*paths, "--per-object"])
    # c is only in the first file; the differences +50 and 0 have a paired standard error of 25
    assert rows[0] == [label, 4, 2, 25.0, 50.0, "+25.0", "25.0", "1 / 0"]
    assert [row[2] for row in rows[1:]] == ["a", "b"] and rows[1][3:6] == [50.0, 100.0, "+50.0"]
    assert "| procedural, tabletop, black | 4 | 2 | 25.0 | 50.0 | +25.0 | 25.0 | 1 / 0 |" in capsys.readouterr().out
    with pytest.raises(ValueError, match="share no scored object"):
        script("compare_results").main([*paths, "--only", "whole sphere"])
    capsys.readouterr()
    for name, digests in (("first.json", {"a": "1", "b": "2", "c": "3"}), ("rerendered.json", {"a": "1", "b": "9"})):
        first["conditions"][label]["view_digests"] = digests  # c: in one file only, so not compared
        (tmp_path / name).write_text(json.dumps(first, default=lambda a: a.tolist()))
    script("compare_results").main([paths[0], str(tmp_path / "rerendered.json")])
    assert capsys.readouterr().out.endswith(f"{label}: the two files saw other renders of b\n")
    (tmp_path / "other.json").write_text("{}")
    with pytest.raises(ValueError, match="not a generalisation.py --out-json file"):
        script("compare_results").main([paths[0], str(tmp_path / "other.json")])
    with pytest.raises(ValueError, match="nowhere.json. not found"):
        script("compare_results").main([paths[0], "nowhere.json"])
    (tmp_path / "seed.json").write_text(json.dumps({**first, "settings": {"seed": 1}}))
    with pytest.raises(ValueError, match=r"other views \(seed differ\)"):
        script("compare_results").main([paths[0], str(tmp_path / "seed.json")])

    symmetric = errors({4: {"a": [1, 20], "b": [30, 40]}})
    symmetric[4]["a"]["symmetry_aware"] = {m: np.asarray([1.0, 2.0]) for m in protocol.SYMMETRY_AWARE}
    aware = {"settings": {}, "conditions": {label: {"refs": protocol.summarize(symmetric)}}}
    (tmp_path / "aware.json").write_text(json.dumps(aware, default=lambda a: a.tolist()))
    capsys.readouterr()
    rows = script("compare_results").main([paths[0], str(tmp_path / "aware.json"), "--symmetry-aware"])
    assert rows[0][3:6] == [25.0, 50.0, "+25.0"]  # a: 50 -> 100 within 15 deg up to its symmetries, b: 0 as before
    assert capsys.readouterr().out.endswith(f"{label}: one file scored a with symmetries, the other without\n")
    assert script("compare_results").main([paths[0], str(tmp_path / "aware.json")])[0][3:6] == [25.0, 25.0, "+0.0"]
    with pytest.raises(ValueError, match="not retrieval"):
        script("compare_results").main([*paths, "--symmetry-aware", "--method", "retrieval"])


def recorded(evaluate, evaluated: list, killed_after: int | None = None):
    """``evaluate`` (protocol.per_query_errors, one object a call) appending each object's name to
    ``evaluated``; with ``killed_after``, a KeyboardInterrupt once it holds that many (a killed run)."""

    def evaluate_and_record(predictor, objects, *rest, **kwargs):
        if killed_after is not None and len(evaluated) >= killed_after:
            raise KeyboardInterrupt
        evaluated.append(objects[0].name)
        return evaluate(predictor, objects, *rest, **kwargs)

    return evaluate_and_record


def test_generalisation_killed_mid_condition_resumes_at_the_object(workspace, trained, tmp_path, monkeypatch):
    generalisation = script("generalisation")
    args, out = resumed_run_args(workspace, trained, tmp_path, "4,8")
    whole = generalisation.main([a for a in args if a != "--resume"])
    out.unlink()
    evaluate, evaluated = generalisation.protocol.per_query_errors, []
    monkeypatch.setattr(generalisation.protocol, "per_query_errors", recorded(evaluate, evaluated, killed_after=1))
    with pytest.raises(KeyboardInterrupt):
        generalisation.main(args)
    saved = json.loads(out.read_text())
    assert saved["conditions"] == {} and list(saved["unfinished"]["procedural, tabletop, black"]["4"]) == evaluated

    monkeypatch.setattr(generalisation.protocol, "per_query_errors", recorded(evaluate, evaluated))
    assert generalisation.main(args) == whole
    assert len(evaluated) == whole["procedural, tabletop, black"]["objects"] > 1
    assert len(set(evaluated)) == len(evaluated)
    assert "unfinished" not in json.loads(out.read_text())


def test_generalisation_keeps_what_it_did_not_run_and_what_it_cannot_check(workspace, trained, tmp_path, monkeypatch):
    """With ``--only``, the unfinished objects of conditions not run stay in ``--out-json`` with their
    symmetries; a finished row whose test set is not here is kept (nothing to find changed); an
    unfinished one's object that loses its symmetries is computed again."""
    generalisation = script("generalisation")
    args, out = resumed_run_args(workspace, trained, tmp_path, "4")
    test_sets = {}
    for name in ("procedural_test", "procedural_sphere_test"):
        (tmp_path / "data" / name).unlink(missing_ok=True)
        shutil.copytree(workspace["test"], test_sets.setdefault(name, tmp_path / "data" / name))
    first = generalisation.renders.open_renders(test_sets["procedural_test"]).object_names("test")[0]
    for folder in test_sets.values():
        (folder / "models_info.json").write_text(json.dumps({first: ABOUT_Z}))
    sphere = "procedural, whole sphere, roll +-30, black"
    evaluate, evaluated = generalisation.protocol.per_query_errors, []
    side = tmp_path / "sphere.json"
    monkeypatch.setattr(generalisation.protocol, "per_query_errors", recorded(evaluate, evaluated, killed_after=1))
    with pytest.raises(KeyboardInterrupt):
        generalisation.main([*args, "--only", sphere, "--out-json", str(side)])
    monkeypatch.setattr(generalisation.protocol, "per_query_errors", evaluate)
    black = generalisation.main([*args, "--merge", str(side)])
    saved = json.loads(out.read_text())
    assert list(saved["conditions"]) == list(black)
    assert list(saved["unfinished"][sphere]["4"]) == evaluated  # not run, not lost
    digest = generalisation.symmetries_digest(test_sets["procedural_sphere_test"])
    assert saved["unfinished_symmetries"] == {sphere: digest} and digest is not None
    older = {**saved, "unfinished_symmetries": digest}  # the format before session 32: one digest
    (older_file := tmp_path / "older.json").write_text(json.dumps(older))
    _, unfinished = generalisation.saved_results(str(older_file), saved["settings"], tmp_path / "data")
    assert unfinished[sphere].symmetries == digest and list(unfinished[sphere].errors[4]) == evaluated

    (test_sets["procedural_sphere_test"] / "models_info.json").write_text("{}")
    monkeypatch.setattr(generalisation.protocol, "per_query_errors", recorded(evaluate, evaluated))
    finished = generalisation.main([*args, "--only", sphere])[sphere]
    assert evaluated.count(evaluated[0]) == 2 and len(evaluated) == 1 + finished["objects"]  # computed again

    side_record = json.loads(side.read_text())
    elsewhere = ["--out-json", str(tmp_path / "new.json")]
    other_digest = tmp_path / "other_digest.json"
    other_digest.write_text(json.dumps({**side_record, "unfinished_symmetries": {sphere: "another"}}))
    with pytest.raises(ValueError, match="on other symmetries"):
        generalisation.main([*args, *elsewhere, "--merge", str(side), str(other_digest)])
    other_errors = json.loads(side.read_text())
    (entry,) = other_errors["unfinished"][sphere]["4"].values()
    entry["model"][0] += 1.0
    (other_errors_file := tmp_path / "other_errors.json").write_text(json.dumps(other_errors))
    with pytest.raises(ValueError, match="has other errors"):
        generalisation.main([*args, *elsewhere, "--merge", str(side), str(other_errors_file)])
    evaluated.clear()
    both = generalisation.main(
        [*args, "--only", "procedural, tabletop, black; roll +-30, black", "--merge", str(other_digest)]
    )
    assert both[sphere] == finished and not evaluated  # finished in --out-json: the stale copy is not looked at

    manifest = test_sets["procedural_test"] / "manifest.json"
    manifest.write_text(json.dumps({**json.loads(manifest.read_text()), "complete": False}))
    assert generalisation.main(args) == black and not evaluated  # a half-rendered set cannot be checked: kept
    shutil.rmtree(test_sets["procedural_test"])
    assert generalisation.main(args) == black and not evaluated  # not rendered again to find it unchanged
    with pytest.raises(ValueError, match="`--merge` reuses and writes the results of `--out-json`: give it"):
        generalisation.main([a for a in args if a not in ("--out-json", str(out), "--resume")] + ["--merge", str(side)])
    saved = json.loads(out.read_text())
    saved["settings"]["extra"] = 1
    out.write_text(json.dumps(saved))
    with pytest.raises(ValueError, match=r"other settings \(extra\)"):  # a key only the file has is named too
        generalisation.main(args)


def test_generalisation_resumed_on_a_new_symmetries_file_keeps_the_objects_it_leaves_without_symmetries(
    workspace, trained, tmp_path, monkeypatch
):
    generalisation = script("generalisation")
    args, out = resumed_run_args(workspace, trained, tmp_path, "4")
    test_set = copied_test_set(workspace, tmp_path)
    evaluate, evaluated = generalisation.protocol.per_query_errors, []
    monkeypatch.setattr(generalisation.protocol, "per_query_errors", recorded(evaluate, evaluated, killed_after=1))
    with pytest.raises(KeyboardInterrupt):
        generalisation.main(args)  # one object scored, without symmetries
    first, second = generalisation.renders.open_renders(test_set).object_names("test")
    assert evaluated == [first]
    (test_set / "models_info.json").write_text(json.dumps({second: ABOUT_Z}))
    monkeypatch.setattr(generalisation.protocol, "per_query_errors", recorded(evaluate, evaluated))
    resumed = generalisation.main(args)["procedural, tabletop, black"]
    assert evaluated == [first, second]  # the first kept: it has no symmetries then or now
    assert resumed["refs"]["4"]["per_object"][second]["symmetric"] and resumed["symmetries"] is not None
    monkeypatch.undo()
    fresh = generalisation.main([*args, "--out-json", str(tmp_path / "fresh.json")])["procedural, tabletop, black"]
    assert resumed == fresh


def test_onboard_cost_times_both_layouts_with_and_without_adaptation(workspace, trained, tmp_path):
    args = ["--checkpoint", str(trained), "--refs", "4", "--repeats", "1", *outputs(workspace)]
    with pytest.raises(ValueError, match="adapts 0 steps"):
        script("onboard_cost").main(args)
    rows = script("onboard_cost").main([*args, "--adapt-steps", "2"])
    assert [row[:3] for row in rows] == [[layout, 4, 4] for layout in script("onboard_cost").LAYOUTS]
    assert all(float(seconds) > 0 for row in rows for seconds in row[3:])
    ((header, *table),) = section_tables(workspace, "onboard_cost")
    assert header[-1] == "s, 2 adaptation steps" and len(table) == 2
    with pytest.raises(ValueError, match="this model has none"):  # segmenter adaptation needs a segmenter
        script("onboard_cost").main([*args, "--adapt-steps", "2", "--segmenter-adapt-steps", "2"])
    copying = [*args, "--adapt-steps", "2", "--adapt-query-views", "2", "--layout", "tabletop, upright"]
    (row,) = script("onboard_cost").main(copying)
    assert len(row) == 6 and all(float(seconds) > 0 for seconds in row[3:])
    ((header, _),) = section_tables(workspace, "onboard_cost_adapt_query_views_2_tabletop")
    assert header[-1] == "s, 2 adaptation steps on 2 query-like copies"
    rendered = [*args, "--adapt-steps", "2", "--extra-views", "5", "--layout", "tabletop, upright"]
    (row,) = script("onboard_cost").main(rendered)
    assert len(row) == 6 and all(float(seconds) > 0 for seconds in row[3:])
    ((header, _),) = section_tables(workspace, "onboard_cost_extra_views_5_tabletop")
    assert header[-1] == "s, 2 adaptation steps on 5 extra views"
    widths = (4, 8)
    seg = segmenter.Segmenter(widths, segmenter.init_variables(jax.random.key(0), widths, 32))
    predictor.load(trained).with_segmenter(seg).save(tmp_path / "with_segmenter")
    segmenting = [*rendered[2:], "--checkpoint", str(tmp_path / "with_segmenter"), "--segmenter-adapt-steps", "1"]
    (row,) = script("onboard_cost").main(segmenting)  # a column for the segmenter alone and one beside the renders
    assert len(row) == 8 and all(float(seconds) > 0 for seconds in row[3:])
    ((header, _),) = section_tables(workspace, "onboard_cost_segmenter_adapt_1_extra_views_5_tabletop")
    assert header[-3:] == [
        "s, 2 adaptation steps after 1 segmenter steps",
        "s, 2 adaptation steps on 5 extra views",
        "s, 2 adaptation steps on 5 extra views after 1 segmenter steps",
    ]


def test_onboard_cost_rotations_are_upright_only_on_the_tabletop():
    onboard_cost = script("onboard_cost")
    tabletop, sphere = (
        onboard_cost.reference_rotations(16, *layout, seed=0) for layout in onboard_cost.LAYOUTS.values()
    )
    chex.assert_shape(sphere, (16, 3, 3))
    assert inplane.roll_spread_deg(tabletop) < 1e-3 < inplane.UPRIGHT_DEG < inplane.roll_spread_deg(sphere)


def test_generalisation_table_adds_a_column_for_a_retrieval_head():
    generalisation = script("generalisation")
    entry = lambda acc: {"acc15": acc, "acc5": 1.0, "median_err": 9.0}  # noqa: E731
    plain = {"model": entry(50.0), "oracle": entry(60.0), "latent_nn": entry(40.0)}
    label = generalisation.CONDITIONS[0].label
    without = generalisation.table({label: {"objects": 3, "refs": {"4": plain}}}, [4])
    with_head = generalisation.table({label: {"objects": 3, "refs": {"4": {**plain, "retrieval": entry(55.5)}}}}, [4])
    assert "retrieval head" not in without and "55.5" not in without
    header, _, row = with_head.splitlines()
    assert header.split(" | ")[3] == "retrieval head" and row.split(" | ")[3] == "55.5"


def test_generalisation_photo_split_picks_the_photos_behind_the_views(workspace):
    objects = common.load_test_objects(str(workspace["test"]), "test", 32, 2)
    views = {
        split: script("generalisation").condition_objects(objects, True, 0.1, 0, photo_split=split)
        for split in ("train", "test")
    }
    assert not np.array_equal(views["train"][0].images, views["test"][0].images)
    np.testing.assert_array_equal(
        views["test"][0].images, script("generalisation").condition_objects(objects, True, 0.1, 0)[0].images
    )


def test_references_on_black_keep_their_renders_and_the_queries_of_the_photo_row(workspace):
    objects = common.load_test_objects(str(workspace["test"]), "test", 32, 2)
    generalisation = script("generalisation")
    on_photos = generalisation.condition_objects(objects, True, 0.1, 0)
    from_mesh = generalisation.condition_objects(objects, True, 0.1, 0, references_on_black=True)
    for obj, photo, mesh in zip(objects, on_photos, from_mesh):
        np.testing.assert_array_equal(mesh.images, obj.images)
        np.testing.assert_array_equal(mesh.query_images, photo.query_images)
        assert not np.array_equal(photo.images, obj.images)


def test_references_on_black_onboard_the_black_row_and_the_photo_row_once(workspace, trained, tmp_path, monkeypatch):
    """With ``--references-on-black`` a test set's black row and photo row share their references: each
    object is onboarded once for both, and each row equals the row run alone; killed between objects, both
    rows resume at the same object."""
    generalisation = script("generalisation")
    args, out = resumed_run_args(workspace, trained, tmp_path, "4")
    args = [*args, "--references-on-black"]
    black, photos = "procedural, tabletop, black", "procedural, tabletop, photos, jittered queries"
    alone = {
        label: generalisation.main([*args, "--only", label, "--out-json", str(tmp_path / "alone.json")])[label]
        for label in (black, photos)
    }
    assert generalisation.onboarding_groups(generalisation.select_conditions(None), True) == [
        [c for c in generalisation.CONDITIONS if c.data == data]
        for data in ("procedural_test", "procedural_sphere_test", generalisation.DEV_MESHES)
    ]
    evaluate, evaluated = generalisation.protocol.per_query_errors, []
    both = [*args, "--only", f"{black};{photos}"]
    monkeypatch.setattr(generalisation.protocol, "per_query_errors", recorded(evaluate, evaluated, killed_after=1))
    with pytest.raises(KeyboardInterrupt):
        generalisation.main(both)
    unfinished = json.loads(out.read_text())["unfinished"]
    assert list(unfinished[black]["4"]) == list(unfinished[photos]["4"]) == evaluated
    monkeypatch.setattr(generalisation.protocol, "per_query_errors", recorded(evaluate, evaluated))
    assert generalisation.main(both) == alone
    assert len(evaluated) == alone[black]["objects"] > 1 and len(set(evaluated)) == len(evaluated)


def test_test_time_options_average_crops_and_rolls_snap_to_references_and_write_their_table(
    workspace, trained, tmp_path
):
    options = script("test_time_options")
    R = np.asarray(rotations.random_rotations(jax.random.key(0), (5,)))
    np.testing.assert_allclose(options.chordal_mean(np.stack([R, R, R])), R, atol=1e-5)
    images = np.random.default_rng(0).integers(0, 256, (2, 32, 32, 3), np.uint8)
    np.testing.assert_array_equal(options.recrop(images, 1.0, 0, 0), images)
    assert not np.array_equal(options.recrop(images, 1.1, 0, 0), images)
    # a prediction 10 deg from reference 1 snaps to it when reference 1 is the nearest latent
    refs = np.stack([np.eye(3, dtype=np.float32), R[0]])
    tilt = np.asarray(rotations.inplane_rotation(np.deg2rad(10.0)), np.float32)
    latents = np.arange(2 * 4, dtype=np.float32).reshape(2, 1, 1, 4)
    stats = {"mean": np.zeros(4, np.float32), "std": np.ones(4, np.float32)}
    snapped = options.snap((R[0] @ tilt)[None], latents, refs, latents[1:], stats)
    np.testing.assert_allclose(snapped[0], R[0], atol=1e-6)

    root = tmp_path / "data"
    root.mkdir()
    (root / "procedural_test").symlink_to(workspace["test"])
    rolling = tmp_path / "rolling"  # references onboarded with their in-plane rolls
    predictor.main(["configure", str(trained), str(rolling), "--inplane-aug", "always"])
    only = "procedural, tabletop, black"
    args = ["--checkpoint", str(rolling), "--data-root", str(root), "--refs", "4,8", "--only", only]
    rows = options.main([*args, *outputs(workspace)])["rows"]
    assert [row[2] for row in rows] == list(options.METHODS)
    (table,) = section_tables(workspace, "test_time_options")
    assert len(table) == 1 + len(options.METHODS)
    # The model's predictions are the protocol's: the references onboarded as the model onboards them.
    rolling_model = common.load_checkpoint(rolling)
    (obj,) = common.load_test_objects(str(workspace["test"]), "test", rolling_model.crop_size, 1)
    estimates, truth = options.object_estimates(rolling_model, obj, [4])[4]
    protocol_said = protocol.object_predictions(rolling_model, obj, 4)
    np.testing.assert_allclose(estimates["model"], protocol_said["model"], atol=1e-5)
    np.testing.assert_allclose(truth, protocol_said["query_rotations"], atol=1e-6)


def test_validation_check_validates_every_model_on_one_set_of_detector_views(workspace, trained):
    check = script("validation_check")
    args = ["--config", "tiny", "--data", str(workspace["train"]), "--models", f"{trained},{trained}"]
    results = check.main([*args, *outputs(workspace)])
    assert list(results) == [str(trained)]  # one entry per distinct model
    (table,) = section_tables(workspace, "validation_check")
    assert len(table) == 3 and table[1][1] == table[2][1]  # the same model twice: the same numbers
    assert table[0][-1] == "oracle" and table[1][-1] == table[2][-1] != "-"
    with pytest.raises(ValueError, match="not a config"):
        check.main(["--config", "nope", "--data", str(workspace["train"]), "--models", str(trained)])


def test_mask_ceiling_puts_views_on_black_and_centres_them(workspace, trained, tmp_path):
    mask_ceiling = script("mask_ceiling")
    objects = common.load_test_objects(str(workspace["test"]), "test", 32, 2)
    for recentre in (False, True):
        shown = mask_ceiling.true_mask_views(objects, 0.1, 0, recentre)
        for obj, original in zip(shown, objects, strict=True):
            assert obj.query_images.shape == original.images.shape and obj.query_images.dtype == np.uint8
            if not recentre:
                np.testing.assert_array_equal(obj.images, original.images)
                continue
            for view in (obj.images[0], obj.query_images[0]):  # the object's centroid is the crop's centre
                rows, cols = np.nonzero(view.max(-1) > 0)
                np.testing.assert_allclose([rows.mean(), cols.mean()], (view.shape[0] - 1) / 2, atol=1.0)
    root = tmp_path / "data"
    root.mkdir()
    for name in mask_ceiling.TEST_SETS:
        (root / name).symlink_to(workspace["test"])
    results = mask_ceiling.main(
        ["--checkpoint", str(trained), "--data-root", str(root), "--refs", "4", *outputs(workspace)]
    )
    assert len(results) == 2 * len(mask_ceiling.TEST_SETS)
    (table,) = section_tables(workspace, "mask_ceiling")
    assert len(table) == 1 + len(results)


def with_a_segmenter_and_test_sets(workspace, trained, tmp_path, test_sets):
    """(the trained model saved with a random segmenter, a data root whose ``test_sets`` are the test split)."""
    widths = (4, 8)
    seg = segmenter.Segmenter(widths, segmenter.init_variables(jax.random.key(0), widths, 32))
    model = tmp_path / "with"
    predictor.load(trained).with_segmenter(seg).save(model)
    root = tmp_path / "data"
    root.mkdir()
    for name in test_sets:
        (root / name).symlink_to(workspace["test"])
    return model, root


def test_segmenter_iou_scores_masks_and_measures_a_models_segmenter_per_test_set(workspace, trained, tmp_path):
    segmenter_iou = script("segmenter_iou")
    truth = np.zeros((1, 4, 4), np.float32)
    truth[0, :2, :2] = 1.0  # a 4-pixel object
    probabilities = np.zeros((1, 4, 4), np.float32)
    probabilities[0, 0, :3] = 0.9  # finds 2 of its pixels, keeps 1 background pixel
    errors = segmenter_iou.mask_errors(probabilities, truth)
    np.testing.assert_allclose([errors["iou"], errors["missed"], errors["kept"]], [2 / 5, 2 / 4, 1 / 4])

    without = tmp_path / "without"
    predictor.load(trained).save(without)
    with pytest.raises(ValueError, match="has no segmenter"):
        segmenter_iou.main(["--checkpoint", str(without)])
    model, root = with_a_segmenter_and_test_sets(workspace, trained, tmp_path, segmenter_iou.TEST_SETS)
    results = segmenter_iou.main(["--checkpoint", str(model), "--data-root", str(root), *outputs(workspace)])
    assert len(results) == 2 * len(segmenter_iou.TEST_SETS)
    for result in results.values():
        assert len(result["per_object"]) == 2
        assert 0.0 <= result["mean"]["iou"] <= 1.0 and result["mean"]["missed"] >= 0.0
    first = common.load_test_objects(str(workspace["test"]), "test", 32, 1)[0]
    on_black = results[f"{segmenter_iou.TEST_SETS[0]}, black"]["per_object"][first.name]
    assert on_black == segmenter_iou.mask_errors(predictor.load(model).foreground(first.images), first.masks)
    (table,) = section_tables(workspace, "segmenter_iou")
    assert [row[1] for row in table[1:]] == ["black", "photos"] * len(segmenter_iou.TEST_SETS)
    first_row = results[f"{segmenter_iou.TEST_SETS[0]}, black"]["per_object"]
    named = [cell.split(" (")[0] for cell in table[1][-1].split(", ")]
    assert named == sorted(first_row, key=lambda name: first_row[name]["iou"])[: segmenter_iou.WORST]  # the worst first


def test_segmenter_iou_adapts_the_segmenter_as_onboarding_does_and_scores_the_held_out_views(
    workspace, trained, tmp_path
):
    segmenter_iou, generalisation = script("segmenter_iou"), script("generalisation")
    test_sets = ("procedural_test", "procedural_test_extra")
    model, root = with_a_segmenter_and_test_sets(workspace, trained, tmp_path, test_sets)
    common_args = ["--checkpoint", str(model), "--data-root", str(root), "--test-sets", "procedural_test"]
    adapting = [*common_args, "--max-objects", "1", "--segmenter-adapt-steps", "2", "--refs", "4"]
    with pytest.raises(ValueError, match="give --segmenter-adapt-steps"):
        segmenter_iou.main([*common_args, "--extra-views"])
    with pytest.raises(ValueError, match="each once"):
        segmenter_iou.main([*common_args, "--test-sets", "procedural_test,procedural_test"])
    with pytest.raises(ValueError, match="leave views to score"):
        segmenter_iou.main([*adapting, "--refs", "100000"])
    results = segmenter_iou.main([*adapting, *outputs(workspace)])
    assert sorted(results) == ["procedural_test, black", "procedural_test, photos"]

    adapting_model = predictor.load(model).with_segmenter_adapt_steps(2)
    first = common.load_test_objects(str(workspace["test"]), "test", adapting_model.crop_size, 1)[0]
    on_photos = generalisation.condition_objects([first], True, 0.0, 0)[0]
    ref_idx, query_idx = protocol.split_references(first.rotations, 4)
    onboarded = adapting_model.onboard(first.images[ref_idx], first.rotations[ref_idx], masks=first.masks[ref_idx])
    adapted = adapting_model.with_segmenter(adapting_model.segmenter._replace(variables=onboarded.segmenter))
    truth = first.masks[query_idx]
    for background, queries in (("black", first.images), ("photos", on_photos.query_images)):
        scored = results[f"procedural_test, {background}"]
        for which, scorer in (("shipped", adapting_model), ("adapted", adapted)):
            expected = segmenter_iou.mask_errors(scorer.foreground(queries[query_idx]), truth)
            assert scored[which]["per_object"][first.name] == expected
    (table,) = section_tables(workspace, "segmenter_iou_adapt_2")
    assert [row[1] for row in table[1:]] == ["black", "photos"]
    black = results["procedural_test, black"]
    assert table[1][3:5] == [f"{black[which]['mean']['iou']:.3f}" for which in ("shipped", "adapted")]

    with_renders = segmenter_iou.main([*adapting, "--extra-views", *outputs(workspace)])
    (renders,) = common.load_test_objects(str(workspace["test"]), "test", adapting_model.crop_size, 1)
    on_both, _ = adapt.adapt_segmenter(
        adapting_model.segmenter,
        np.concatenate([first.images[ref_idx], renders.images]),
        np.concatenate([first.masks[ref_idx], renders.masks]),
        adapting_model.segmenter_adapt_config,
    )
    expected = segmenter_iou.mask_errors(
        adapting_model.with_segmenter(on_both).foreground(first.images[query_idx]), truth
    )
    assert with_renders["procedural_test, black"]["adapted"]["per_object"][first.name] == expected
    section_tables(workspace, "segmenter_iou_adapt_2_extra_views")


def test_cpu_floors_convolution_as_nine_dots_is_the_convolution():
    cpu_floors = script("cpu_floors")
    rng = np.random.default_rng(0)
    x = jax.numpy.asarray(rng.standard_normal((2, 8, 8, 5), np.float32))
    w = jax.numpy.asarray(rng.standard_normal((3, 3, 5, 7), np.float32))
    chex.assert_trees_all_close(cpu_floors._conv_as_dots(x, w), cpu_floors._conv(x, w), atol=1e-4)
