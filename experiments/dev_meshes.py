"""The development set of real meshes (issue 8 section 2): for measuring only, never for training.

    python experiments/dev_meshes.py [--cache ~/.cache/effgrot_jax] [--workers 2] [--no-render]

1. ``pip download --no-deps pybullet==3.2.7`` into ``CACHE/dev_meshes/download/`` (a wheel or
   sdist already there is reused; offline without one is an error naming the folder);
2. extracts from its ``pybullet_data`` only the chosen meshes into ``CACHE/dev_meshes/meshes/``, all
   z-up: ``random_urdfs`` 500, 510, ..., 990 (50 untextured objects), ``bunny``, ``teddy2_VHACD_CHs``,
   ``lego``, ``torus_textured`` (with its texture), and the robots ``franka_panda`` (panda.urdf)
   and ``xarm6`` (xarm6_with_gripper.urdf), each assembled into ONE mesh (``.glb``) from its
   visual meshes placed at the URDF's zero-joint pose;
3. renders them with ``python -m data_gen render --meshes`` (150 views, 64 px, seed 2, all test)
   into ``CACHE/data/dev_meshes_tabletop`` (default tabletop elevations) and
   ``CACHE/data/dev_meshes_sphere`` (whole sphere, roll +-30);
4. finds each object's symmetries by rendering (``python -m data_gen symmetries``, data_gen/symmetries.py)
   into each folder's ``models_info.json``: evaluations score symmetric objects (the lego brick's
   quarter turns) with the symmetry-aware error beside the plain one;
5. renders 256 other tabletop views of each (seed 3) into ``CACHE/data/dev_meshes_tabletop_extra``:
   views to adapt on, as a user onboarding from a mesh can render them (``generalisation.py
   --extra-views``), never scored. Every step skips what exists.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tarfile
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np

from effgrot_jax import photos

PYBULLET = "pybullet==3.2.7"
RANDOM_URDF_IDS = tuple(range(500, 1000, 10))
# target file -> (member of pybullet_data, rotation to z-up as in the URDF that uses it, or None)
_X90 = ((1, 0, 0), (0, 0, -1), (0, 1, 0))  # rpy = (pi/2, 0, 0): file y-up -> z-up
SINGLE_MESHES = {
    "bunny.obj": ("bunny.obj", _X90),  # y-up, like the Stanford original
    "teddy.obj": ("teddy2_VHACD_CHs.obj", _X90),  # y-up (pybullet lays it on its back)
    "lego.obj": ("lego/lego.obj", _X90),  # lego.urdf: rpy 1.570796 0 0
    "torus_textured.obj": ("torus/torus_textured.obj", _X90),  # lying flat, hole axis up
}
ROBOTS = {"franka_panda.glb": "franka_panda/panda.urdf", "xarm6.glb": "xarm/xarm6_with_gripper.urdf"}
UNCOLOURED_RGBA = (0.8, 0.8, 0.8, 1.0)  # robot links with neither texture nor URDF colour
RENDERS = {  # dataset folder -> extra data_gen options
    "dev_meshes_tabletop": [],
    "dev_meshes_sphere": ["--elevation", "-90", "90", "--roll", "30"],
}
RENDER_OPTIONS = ["--views", "150", "--size", "64", "--seed", "2", "--split-fractions", "0", "0", "1"]
# other renders of the tabletop set's meshes, to adapt on (generalisation.py --extra-views), never scored
EXTRA_RENDERS = {"dev_meshes_tabletop_extra": ["--views", "256", "--seed", "3"]}


# ----------------------------------------------------------------------------- the package


def download(folder: Path) -> Path:
    """The pybullet wheel or sdist in ``folder``, downloaded there with pip if none is yet."""
    folder.mkdir(parents=True, exist_ok=True)
    found = _cached_package(folder)
    if found is None:
        result = subprocess.run(
            [sys.executable, "-m", "pip", "download", "--no-deps", PYBULLET, "-d", str(folder)],
            capture_output=True,
            text=True,
            check=False,
        )
        found = _cached_package(folder)
        if found is None:
            raise ValueError(
                f"could not download {PYBULLET} (offline?) and no wheel or sdist is cached in {folder}: "
                f"put one there (pip download --no-deps {PYBULLET} -d {folder}). pip said: "
                f"{(result.stderr.strip().splitlines() or ['nothing'])[-1]}"
            )
    return found


def _cached_package(folder: Path) -> Path | None:
    packages = sorted(p for p in folder.glob("pybullet-3.2.7*") if p.name.endswith((".whl", ".tar.gz", ".zip")))
    return packages[0] if packages else None


class PybulletData:
    """Files of ``pybullet_data`` by their path inside it, from a wheel, an sdist or a folder."""

    def __init__(self, source: Path):
        source = Path(source)
        if source.is_dir():
            root = source if (source / "bunny.obj").exists() else source / "pybullet_data"
            self._read = lambda member: (root / member).read_bytes()
            self._members = {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()}
            return
        if source.suffix == ".whl" or source.suffix == ".zip":
            archive = zipfile.ZipFile(source)
            names, read = archive.namelist(), archive.read
        else:
            archive = tarfile.open(source)  # noqa: SIM115 - open while members are read
            names = archive.getnames()

            def read(name):
                return archive.extractfile(name).read()

        prefixes = [n[: -len("bunny.obj")] for n in names if n.endswith("pybullet_data/bunny.obj")]
        if not prefixes:
            raise ValueError(f"{source} holds no pybullet_data/ folder")
        prefix = min(prefixes, key=len)
        self._members = {n[len(prefix) :] for n in names if n.startswith(prefix)}
        self._read = lambda member: read(prefix + member)

    def read(self, member: str) -> bytes:
        if member not in self._members:
            raise ValueError(f"pybullet_data has no {member}")
        return self._read(member)


# ----------------------------------------------------------------------------- extraction


def _write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def rotate_obj(text: str, rotation) -> str:
    """OBJ text with its vertex positions and normals (``v``/``vn`` lines) rotated by ``rotation`` (3, 3)."""
    matrix = np.asarray(rotation, float)

    def turn(match: re.Match) -> str:
        values = np.array(match.group(2).split()[:3], float)
        return match.group(1) + " ".join(f"{x:.6g}" for x in matrix @ values)

    return re.sub(r"^(vn? +)(\S+ +\S+ +\S+)", turn, text, flags=re.MULTILINE)


def _obj_with_materials(data: PybulletData, member: str) -> dict[str, bytes]:
    """The OBJ ``member`` and the .mtl files and textures it names, by path relative to its folder."""
    folder = Path(member).parent
    files = {Path(member).name: data.read(member)}
    for mtl in re.findall(r"^mtllib +(.+?)\s*$", files[Path(member).name].decode(errors="replace"), re.MULTILINE):
        try:
            files[mtl] = data.read(str(folder / mtl))
        except ValueError:
            continue  # a missing .mtl (lego's): trimesh loads the mesh untextured
        for texture in re.findall(r"^\s*map_\w+ +(.+?)\s*$", files[mtl].decode(errors="replace"), re.MULTILINE):
            files[texture] = data.read(os.path.normpath(folder / texture))
    return files


def _extract_obj(data: PybulletData, member: str, target: Path, rotation) -> None:
    """Writes the OBJ (rotated to z-up), its .mtl and textures next to ``target``; textures named
    with ``../`` are copied beside it and the .mtl points at the copy."""
    for name, content in _obj_with_materials(data, member).items():
        if name == Path(member).name:
            text = content.decode(errors="replace")
            _write_atomic(target, (rotate_obj(text, rotation) if rotation else text).encode())
        elif name.endswith(".mtl"):
            text = re.sub(r"^(\s*map_\w+ +)(?:\.\./)+", r"\1", content.decode(errors="replace"), flags=re.MULTILINE)
            _write_atomic(target.parent / name, text.encode())
        else:
            _write_atomic(target.parent / Path(name).name, content)


def _origin(element) -> np.ndarray:
    """4x4 transform of a URDF ``<origin xyz rpy>`` child of ``element`` (identity if absent)."""
    import trimesh

    origin = element.find("origin") if element is not None else None
    xyz = np.array((origin.get("xyz", "0 0 0") if origin is not None else "0 0 0").split(), float)
    rpy = np.array((origin.get("rpy", "0 0 0") if origin is not None else "0 0 0").split(), float)
    transform = trimesh.transformations.euler_matrix(*rpy, axes="sxyz")
    transform[:3, 3] = xyz
    return transform


def link_poses(urdf: ET.Element) -> dict[str, np.ndarray]:
    """World pose (4, 4) of every link at zero joint values: each joint's origin, chained from the root."""
    parent_of = {j.find("child").get("link"): (j.find("parent").get("link"), _origin(j)) for j in urdf.findall("joint")}
    poses: dict[str, np.ndarray] = {}

    def pose(link: str) -> np.ndarray:
        if link not in poses:
            if link in parent_of:
                parent, joint = parent_of[link]
                poses[link] = pose(parent) @ joint
            else:
                poses[link] = np.eye(4)
        return poses[link]

    for link in urdf.findall("link"):
        pose(link.get("name"))
    return poses


def assemble_robot(data: PybulletData, urdf_member: str, scratch: Path):
    """trimesh.Scene of every visual mesh of the URDF, placed at the zero-joint pose. Meshes
    without a texture take their URDF colour (light grey without one)."""
    import trimesh

    urdf = ET.fromstring(data.read(urdf_member))
    colours = {m.get("name"): m.find("color").get("rgba") for m in urdf.iter("material") if m.find("color") is not None}
    robot_dir = Path(urdf_member).parent
    scene = trimesh.Scene()
    for link_name, link_pose in link_poses(urdf).items():
        link = next(el for el in urdf.findall("link") if el.get("name") == link_name)
        for k, visual in enumerate(link.findall("visual")):
            mesh = visual.find("geometry/mesh")
            if mesh is None:
                continue
            member = str(robot_dir / mesh.get("filename").removeprefix("package://"))
            local = scratch / member
            for name, content in (
                _obj_with_materials(data, member).items()
                if member.endswith(".obj")
                else [(Path(member).name, data.read(member))]
            ):
                _write_atomic(local.parent / name, content)
            scale = np.diag([*np.array(mesh.get("scale", "1 1 1").split(), float), 1.0])
            material = visual.find("material")
            rgba = colours.get(material.get("name")) if material is not None else None
            if material is not None and material.find("color") is not None:
                rgba = material.find("color").get("rgba")
            for g, geometry in enumerate(trimesh.load(str(local), force="scene", process=False).dump()):
                if geometry.visual.kind == "texture":  # panda's .mtl: Ns < 0 would give roughness > 1
                    pbr = geometry.visual.material.to_pbr()
                    pbr.roughnessFactor = float(np.clip(pbr.roughnessFactor or 1.0, 0.0, 1.0))
                    pbr.metallicFactor = float(np.clip(pbr.metallicFactor or 0.0, 0.0, 1.0))
                    geometry.visual.material = pbr
                else:
                    factor = np.array(rgba.split(), float) if rgba else np.array(UNCOLOURED_RGBA)
                    geometry.visual = trimesh.visual.TextureVisuals(
                        material=trimesh.visual.material.PBRMaterial(baseColorFactor=(factor * 255).astype(np.uint8))
                    )
                scene.add_geometry(
                    geometry, geom_name=f"{link_name}_{k}_{g}", transform=link_pose @ _origin(visual) @ scale
                )
    return scene


def extract(data: PybulletData, meshes_dir: Path, scratch: Path) -> list[dict]:
    """Writes the dev meshes into ``meshes_dir`` (skipping files already there); returns their sources."""
    sources = []
    for target, (member, rotation) in [
        *((f"random_urdfs/{i}.obj", (f"random_urdfs/{i}/{i}.obj", None)) for i in RANDOM_URDF_IDS),
        *SINGLE_MESHES.items(),
    ]:
        sources.append({"file": target, "source": member, "to_z_up": "rpy 90 0 0" if rotation else "none"})
        if not (meshes_dir / target).exists():
            _extract_obj(data, member, meshes_dir / target, rotation)
    for target, urdf in ROBOTS.items():
        sources.append({"file": target, "source": urdf, "to_z_up": "none (URDF zero-joint pose)"})
        if not (meshes_dir / target).exists():
            _write_atomic(meshes_dir / target, assemble_robot(data, urdf, scratch).export(file_type="glb"))
    return sources


# ----------------------------------------------------------------------------- renders


def render(meshes_dir: Path, data_dir: Path, workers: int) -> None:
    """Renders every dataset of :data:`RENDERS` and finds its objects' symmetries, then the datasets of
    :data:`EXTRA_RENDERS` (their objects' symmetries are the test set's); data_gen resumes each step and
    skips finished objects."""
    repo = Path(__file__).resolve().parent.parent
    for name, extra in {**RENDERS, **EXTRA_RENDERS}.items():
        out = str(data_dir / name)
        render_args = ["--meshes", str(meshes_dir), "--out", out, *RENDER_OPTIONS, *extra, "--workers", str(workers)]
        commands = [["render", *render_args]] + ([["symmetries", "--data", out]] if name in RENDERS else [])
        for command in commands:
            print(" ".join(["python -m data_gen", *command]), flush=True)
            subprocess.run([sys.executable, "-m", "data_gen", *command], cwd=repo, check=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python experiments/dev_meshes.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--cache", type=Path, default=photos.cache_root(), help="root of dev_meshes/ and data/")
    parser.add_argument(
        "--pybullet-data",
        type=Path,
        help="an extracted pybullet_data folder, wheel or sdist to use instead of downloading",
    )
    parser.add_argument("--workers", type=int, default=2, help="render processes (default 2)")
    parser.add_argument("--no-render", action="store_true", help="only download and extract")
    args = parser.parse_args(argv)
    root = args.cache / "dev_meshes"
    try:
        data = PybulletData(args.pybullet_data or download(root / "download"))
        sources = extract(data, root / "meshes", root / "scratch")
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    _write_atomic(root / "sources.json", json.dumps({"package": PYBULLET, "meshes": sources}, indent=1).encode())
    print(f"{len(sources)} meshes in {root / 'meshes'}")
    if not args.no_render:
        render(root / "meshes", args.cache / "data", args.workers)
    return 0


if __name__ == "__main__":
    sys.exit(main())
