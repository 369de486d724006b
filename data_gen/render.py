"""Headless rendering with pyrender: GL platform choice, one reused renderer per process, lighting."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np

from data_gen import cameras
from data_gen.procedural import Part

GL_PLATFORMS = ("egl", "osmesa")
MISSING_GL_HELP = (
    "no headless OpenGL platform works (tried PYOPENGL_PLATFORM={tried}). Install the system "
    "libraries: `apt-get install -y libegl1 libgl1-mesa-dri` (EGL; or `libosmesa6` for OSMesa). "
    "Last error: {error}"
)
_PROBE = "import pyrender; r = pyrender.OffscreenRenderer(8, 8); r.delete()"
_chosen_platform: str | None = None  # probed once per process
_renderer = None  # the process's single OffscreenRenderer: a second one fails with an EGL error


def choose_gl_platform() -> str:
    """Sets ``PYOPENGL_PLATFORM`` to the first platform that can render here, and returns it.

    Each candidate is tried in a subprocess, because PyOpenGL fixes its platform at import;
    an already set ``PYOPENGL_PLATFORM`` is the only candidate; the probe runs once per process.
    Raises RuntimeError naming the system packages to install when none works.
    """
    global _chosen_platform
    preset = os.environ.get("PYOPENGL_PLATFORM")
    if _chosen_platform is not None and preset == _chosen_platform:
        return _chosen_platform
    candidates = (preset,) if preset else GL_PLATFORMS
    error = ""
    for platform in candidates:
        env = dict(os.environ, PYOPENGL_PLATFORM=platform)
        probe = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=120)
        if probe.returncode == 0:
            os.environ["PYOPENGL_PLATFORM"] = _chosen_platform = platform
            return platform
        error = (probe.stderr.strip().splitlines() or [f"exit code {probe.returncode}"])[-1]
    raise RuntimeError(MISSING_GL_HELP.format(tried=", ".join(candidates), error=error))


def get_renderer(size: int):
    """The process's OffscreenRenderer, created on first use and resized as needed."""
    global _renderer
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import pyrender

    if _renderer is None:
        _disable_multisampling()
        _renderer = pyrender.OffscreenRenderer(size, size)
    elif _renderer.viewport_width != size:
        _renderer.viewport_width = _renderer.viewport_height = size
    return _renderer


def _disable_multisampling() -> None:
    """Makes pyrender allocate its multisample buffers with 1 sample instead of 4.

    pyrender always renders 4x MSAA; on llvmpipe that doubles the cost of a view, and we
    antialias anyway by rendering at twice the crop size and area-downsampling.
    """
    import pyrender.renderer

    storage = pyrender.renderer.glRenderbufferStorageMultisample
    if getattr(storage, "single_sample", False):
        return

    def single_sample(target, samples, internal_format, width, height):
        return storage(target, 0, internal_format, width, height)

    single_sample.single_sample = True
    pyrender.renderer.glRenderbufferStorageMultisample = single_sample


def sample_lights(rng: np.random.Generator, num_views: int) -> dict[str, np.ndarray]:
    """Random lighting per view: ambient level (V,), key and fill light directions in camera axes
    (V, 3) (the direction light travels, towards the object from the camera's side), intensities
    (V,) and a mild colour tint (V, 3)."""

    def towards_object(n: int, spread: float) -> np.ndarray:
        d = rng.normal(size=(n, 3)) * [spread, spread, 1.0]
        d[:, 2] = np.abs(d[:, 2]) + 0.3
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    return {
        "ambient": rng.uniform(0.15, 0.45, num_views),
        "key_direction": towards_object(num_views, 1.0),
        "key_intensity": rng.uniform(2.0, 5.0, num_views),
        "key_colour": 1.0 - rng.uniform(0.0, 0.15, (num_views, 3)),
        "fill_direction": towards_object(num_views, 2.0),
        "fill_intensity": rng.uniform(0.0, 1.5, num_views),
    }


def _light_pose(direction_world: np.ndarray) -> np.ndarray:
    """Pose whose -z axis (a pyrender directional light's direction) is ``direction_world``."""
    z = -direction_world / np.linalg.norm(direction_world)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    return pose


def _atlas_primitive(parts: list[Part]):
    """One pyrender primitive for all parts (one draw call: pyrender's per-draw Python overhead
    costs more than the rasterising), their textures side by side in one atlas."""
    import pyrender

    n, texels = len(parts), parts[0].texture.shape[1]
    inset = 1.0 / texels  # keeps linear filtering inside each part's tile
    uvs = [np.stack([(k + inset + p.uvs[:, 0] * (1 - 2 * inset)) / n, p.uvs[:, 1]], -1) for k, p in enumerate(parts)]
    material = pyrender.MetallicRoughnessMaterial(
        baseColorTexture=pyrender.Texture(
            source=np.concatenate([p.texture for p in parts], axis=1), source_channels="RGB"
        ),
        metallicFactor=float(np.mean([p.metallic for p in parts])),
        roughnessFactor=float(np.mean([p.roughness for p in parts])),
    )
    return pyrender.Primitive(
        positions=np.concatenate([p.positions for p in parts]),
        normals=np.concatenate([p.normals for p in parts]),
        texcoord_0=np.concatenate(uvs).astype(np.float32),
        material=material,
    )


def to_pyrender_mesh(obj):
    """pyrender.Mesh of a procedural object (list of Part) or of loaded trimesh geometries."""
    import pyrender

    if obj and isinstance(obj[0], Part):
        return pyrender.Mesh(primitives=[_atlas_primitive(obj)])
    # Per-face colours cannot be smooth-shaded in pyrender: those geometries are drawn flat.
    return pyrender.Mesh(
        primitives=[
            primitive
            for geometry in obj
            for primitive in pyrender.Mesh.from_trimesh(geometry, smooth=geometry.visual.kind != "face").primitives
        ]
    )


def render_views(
    mesh, R: np.ndarray, t: np.ndarray, K: np.ndarray, lights: dict[str, np.ndarray], render_size: int
) -> tuple[np.ndarray, np.ndarray]:
    """Renders ``mesh`` (pyrender.Mesh, object frame = world) from V OpenCV cameras.

    R (V, 3, 3), t (V, 3), K (3, 3), lights from :func:`sample_lights`.
    Returns (rgb (V, S, S, 3) uint8 on black, mask (V, S, S) bool), S = ``render_size``.
    """
    import pyrender

    renderer = get_renderer(render_size)
    scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.3, 0.3, 0.3])
    scene.add(mesh)
    # pyrender measures the principal point from pixel edges, OpenCV from pixel centres.
    camera = pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, znear=0.05, zfar=100.0)
    camera_node = scene.add(camera)
    key, fill = pyrender.DirectionalLight(), pyrender.DirectionalLight()
    key_node, fill_node = scene.add(key), scene.add(fill)
    rgbs, masks = [], []
    for v in range(len(R)):
        scene.set_pose(camera_node, cameras.gl_camera_pose(R[v], t[v]))
        scene.ambient_light = np.full(3, lights["ambient"][v])
        key.intensity, key.color = float(lights["key_intensity"][v]), lights["key_colour"][v]
        fill.intensity = float(lights["fill_intensity"][v])
        scene.set_pose(key_node, _light_pose(R[v].T @ lights["key_direction"][v]))
        scene.set_pose(fill_node, _light_pose(R[v].T @ lights["fill_direction"][v]))
        colour, depth = renderer.render(scene)
        rgbs.append(colour)
        masks.append(depth > 0)
    return np.stack(rgbs), np.stack(masks)
