"""Procedural objects, version 2: household-object-like assemblies of 1-6 parts.

Part shapes: surfaces of revolution of random profiles (bottles, cans, vases, bowls, cups,
plates, lids), lofts and extrusions of random star-shaped sections, noise-displaced blobs
(fruit, toys), thin flat parts (blades, boards), rounded boxes, tube arcs (mug handles) and the
version-1 primitives. Objects follow an archetype (vessel, tool, toy, box, free composite) whose
extra parts attach to the surface of the parts before them, so most objects are asymmetric.

Materials: plain uniform colours (mostly grey, white, black or low saturation), version 1's
saturated patterns, or crops of photographs; half of the objects use one material for all parts.
The surface finish (matte, glossy, metallic) is per object.
"""

from __future__ import annotations

import cv2
import numpy as np
import trimesh

from data_gen.procedural import (
    PRIMITIVES,
    TEXTURE_SIZE,
    Part,
    normalise,
    part_transform,
    place_part,
    procedural_texture,
)

_SECTIONS = 24  # points around a section / revolution


def _ring_mesh(rings: np.ndarray, caps: bool = True) -> trimesh.Trimesh:
    """A closed (with ``caps``) tube through rings (L, K, 3) of K points each, outward facing."""
    n_levels, k = rings.shape[:2]
    idx = np.arange(n_levels * k).reshape(n_levels, k)
    a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
    c, d = np.roll(idx[1:], -1, axis=1), idx[1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    vertices = rings.reshape(-1, 3)
    if caps:
        first, last = len(vertices), len(vertices) + 1
        vertices = np.concatenate([vertices, rings[0].mean(0, keepdims=True), rings[-1].mean(0, keepdims=True)])
        ring0, ring1 = idx[0], idx[-1]
        faces = np.concatenate(
            [
                faces,
                np.stack([np.full(k, first), np.roll(ring0, -1), ring0], -1),
                np.stack([np.full(k, last), ring1, np.roll(ring1, -1)], -1),
            ]
        )
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    if caps and mesh.volume < 0:
        mesh.invert()
    return mesh


def _star_section(rng: np.random.Generator, roughness: float) -> np.ndarray:
    """(K, 2) counter-clockwise star-shaped closed curve around the origin, radius about 1."""
    theta = np.linspace(0.0, 2.0 * np.pi, _SECTIONS, endpoint=False)
    kind = rng.integers(3)
    if kind == 0:  # smooth random radius
        radius = 1.0 + sum(
            rng.uniform(-roughness, roughness) * np.cos(f * theta + rng.uniform(0, 2 * np.pi)) for f in (1, 2, 3)
        )
    elif kind == 1:  # rounded rectangle (superellipse)
        aspect, power = rng.uniform(0.4, 1.0), rng.uniform(3.0, 8.0)
        radius = (np.abs(np.cos(theta)) ** power + np.abs(np.sin(theta) / aspect) ** power) ** (-1.0 / power)
    else:  # ellipse
        aspect = rng.uniform(0.5, 1.0)
        radius = aspect / np.sqrt((aspect * np.cos(theta)) ** 2 + np.sin(theta) ** 2)
    radius = np.maximum(radius, 0.3)
    return np.stack([radius * np.cos(theta), radius * np.sin(theta)], -1)


def _loft(section: np.ndarray, radii: np.ndarray, heights: np.ndarray, offsets: np.ndarray | None = None):
    """Rings ``offsets + radii * section`` at ``heights`` (L,), closed: a revolution when the section is a circle."""
    offsets = np.zeros((len(radii), 2)) if offsets is None else offsets
    xy = offsets[:, None, :] + np.maximum(radii, 0.01)[:, None, None] * section[None]
    return _ring_mesh(np.concatenate([xy, np.broadcast_to(heights[:, None, None], xy.shape[:2] + (1,))], -1))


def _circle() -> np.ndarray:
    theta = np.linspace(0.0, 2.0 * np.pi, _SECTIONS, endpoint=False)
    return np.stack([np.cos(theta), np.sin(theta)], -1)


def _vessel_profile(rng: np.random.Generator) -> tuple[str, np.ndarray, np.ndarray]:
    """(kind, radii, heights) of a random revolved profile, radius about 0.5, height 0.1-1.5."""
    kind = str(rng.choice(["can", "bottle", "vase", "bowl", "cup", "plate", "lid"]))
    r = rng.uniform(0.3, 0.5)
    if kind == "can":
        h = rng.uniform(0.6, 1.4)
        return kind, r * np.array([0.9, 1, 1, 0.92]), h * np.array([0, 0.03, 0.97, 1])
    if kind == "bottle":
        h, neck, shoulder = rng.uniform(1.0, 1.6), rng.uniform(0.2, 0.45), rng.uniform(0.45, 0.7)
        radii = r * np.array([0.9, 1, 1, 0.8, neck + 0.1, neck, neck, neck * 1.15, neck * 1.15])
        heights = h * np.array([0, 0.02, shoulder, shoulder + 0.08, shoulder + 0.18, shoulder + 0.24, 0.95, 0.95, 1])
        return kind, radii, heights
    if kind == "vase":
        h = rng.uniform(0.8, 1.6)
        control = rng.uniform(0.35, 1.0, 5)
        heights = np.linspace(0, 1, 12)
        return kind, r * np.interp(heights, np.linspace(0, 1, 5), control), h * heights
    wall = rng.uniform(0.04, 0.1)
    if kind in ("bowl", "plate"):
        h = rng.uniform(0.35, 0.7) * r if kind == "bowl" else rng.uniform(0.06, 0.15) * r
        s = np.linspace(0, 1, 7)
        outer = r * (0.45 + 0.55 * np.sqrt(s)) if kind == "bowl" else r * np.where(s < 0.3, 0.7, 1.0)
        radii = np.concatenate([outer, (outer - wall * r)[::-1]])
        heights = np.concatenate([h * s, (wall * r + (h - wall * r) * s)[::-1]])
        return kind, radii, heights
    if kind == "cup":
        h = rng.uniform(0.6, 1.2)
        radii = r * np.array([0.85, 1, 1, 1 - wall, 1 - wall, 0.85 - wall])
        heights = h * np.array([0, 0.05, 1, 1, 0.1, 0.1])
        return kind, radii, heights
    h = rng.uniform(0.08, 0.2)  # lid with a knob
    radii = r * np.array([1, 1, 0.9, 0.22, 0.22, 0.3, 0.3])
    return kind, radii, h * np.array([0, 0.5, 1, 1, 1.8, 1.8, 2.4])


def vessel(rng: np.random.Generator) -> tuple[str, trimesh.Trimesh]:
    kind, radii, heights = _vessel_profile(rng)
    section = _circle() if rng.random() < 0.7 else _star_section(rng, 0.08)
    mesh = _loft(section, radii, heights)
    mesh.apply_translation([0, 0, -heights.max() / 2])
    return kind, mesh


def handle_arc(rng: np.random.Generator, span: float) -> trimesh.Trimesh:
    """A partial torus in the xz plane bulging towards +x, its ends at x=0, z=+-span/2."""
    thickness = rng.uniform(0.03, 0.07) * span * 2
    half_angle = np.deg2rad(rng.uniform(60, 95))
    bend = span / 2 / np.sin(half_angle)
    angles = np.linspace(-half_angle, half_angle, 14)
    centre = np.array([-bend * np.cos(half_angle), 0, 0])
    flat = rng.uniform(0.5, 1.0)
    theta = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    rings = []
    for a in angles:
        radial, tangent_normal = np.array([np.cos(a), 0, np.sin(a)]), np.array([0, 1.0, 0])
        pts = (
            centre
            + bend * radial
            + thickness * (np.cos(theta)[:, None] * radial * flat + np.sin(theta)[:, None] * tangent_normal)
        )
        rings.append(pts)
    return _ring_mesh(np.array(rings))


def blob(rng: np.random.Generator) -> trimesh.Trimesh:
    """Icosphere with smooth low-frequency radial noise (fruit, pebbles, toy bodies)."""
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    d = mesh.vertices / np.linalg.norm(mesh.vertices, axis=-1, keepdims=True)
    radius = np.ones(len(d))
    for _ in range(int(rng.integers(2, 6))):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        radius += rng.uniform(0.03, 0.1) * np.sin(
            rng.uniform(0.7, 2.2) * (d @ axis) * np.pi + rng.uniform(0, 2 * np.pi)
        )
    mesh.vertices = 0.5 * d * radius[:, None] * rng.uniform(0.6, 1.0, 3)
    return mesh


def rounded_box(rng: np.random.Generator) -> trimesh.Trimesh:
    """A box with rounded edges: each octant of a small sphere pushed out to a box corner."""
    half = rng.uniform(0.2, 0.5, 3)
    bevel = rng.uniform(0.1, 0.9) * half.min()
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=bevel)
    mesh.vertices = mesh.vertices + np.sign(mesh.vertices) * (half - bevel)
    return mesh


def flat_part(rng: np.random.Generator) -> trimesh.Trimesh:
    """A thin part: a blade (tapered extrusion), a board or a disc-like slab, thickness 2-8% of its length."""
    length = 1.0
    thickness = rng.uniform(0.02, 0.08)
    if rng.random() < 0.5:  # blade: a tapered section, pointed or rounded at one end
        s = np.linspace(0, 1, 8)
        width = rng.uniform(0.1, 0.3) * (1 - s ** rng.uniform(1.5, 4)) + 0.01
        ring = np.concatenate([np.stack([s * length, width], -1), np.stack([s[::-1] * length, -width[::-1]], -1)])
        ring[:, 0] -= length / 2
        rings = np.stack(
            [np.concatenate([ring, np.full((len(ring), 1), z)], -1) for z in (-thickness / 2, thickness / 2)]
        )
        return _ring_mesh(rings)
    section = _star_section(rng, 0.1)
    return _loft(section * [0.5, rng.uniform(0.15, 0.5)], np.ones(2), np.array([-thickness / 2, thickness / 2]))


def lofted(rng: np.random.Generator) -> trimesh.Trimesh:
    """A loft of a random section along a bent, tapering path (handles, bodies), or a plain extrusion."""
    levels = 2 if rng.random() < 0.4 else 8
    heights = np.linspace(-0.5, 0.5, levels)
    radii = (
        np.interp(heights, [-0.5, 0.5], rng.uniform(0.12, 0.3, 2)) if levels > 2 else np.full(2, rng.uniform(0.15, 0.4))
    )
    bend = rng.uniform(-0.25, 0.25, 2) * (levels > 2)
    offsets = bend[None] * (heights[:, None] + 0.5) ** 2
    return _loft(_star_section(rng, 0.15), radii, heights, offsets)


def _primitive(rng: np.random.Generator) -> trimesh.Trimesh:
    """A version-1 primitive with a random anisotropic scale."""
    mesh = PRIMITIVES[str(rng.choice(sorted(PRIMITIVES)))](rng)
    mesh.apply_transform(np.diag(np.append(rng.uniform(0.3, 1.0, 3), 1.0)))
    return mesh


_SHAPES = {
    "blob": blob,
    "rounded_box": rounded_box,
    "flat": flat_part,
    "lofted": lofted,
    "primitive": _primitive,
    "vessel": lambda rng: vessel(rng)[1],
}


# --- materials ---------------------------------------------------------------------------------


def plain_colour(rng: np.random.Generator) -> np.ndarray:
    """RGB float32 (3,): 60% neutral (grey, white, black, low saturation), 40% any hue, moderate saturation."""
    if rng.random() < 0.6:
        hsv = [rng.uniform(0, 180), rng.uniform(0, 35), rng.uniform(15, 245)]
    else:
        hsv = [rng.uniform(0, 180), rng.uniform(40, 210), rng.uniform(50, 240)]
    return cv2.cvtColor(np.array([[hsv]], np.uint8), cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32)


def photo_texture(rng: np.random.Generator, photos: list[np.ndarray]) -> np.ndarray:
    """A random crop of a random photo, resized to the texture size, randomly flipped and tinted."""
    from effgrot_jax.backgrounds import random_crops

    crop = random_crops(rng, photos, 1, TEXTURE_SIZE)[0].astype(np.float32)
    crop = crop * rng.uniform(0.7, 1.2, 3) + rng.uniform(-20, 20)
    return crop.clip(0, 255).astype(np.uint8)


def random_texture(rng: np.random.Generator, photos: list[np.ndarray]) -> np.ndarray:
    """(T, T, 3) uint8: plain (55%), a saturated pattern (25%) or a photo crop (20%, if any photos)."""
    u = rng.random()
    if u < 0.55 or (u >= 0.8 and not photos):
        return np.broadcast_to(plain_colour(rng).astype(np.uint8), (TEXTURE_SIZE, TEXTURE_SIZE, 3)).copy()
    if u < 0.8:
        return procedural_texture(rng)
    return photo_texture(rng, photos)


def random_finish(rng: np.random.Generator) -> tuple[float, float]:
    """(roughness, metallic): matte 60%, glossy plastic 28%, metallic 12%."""
    u = rng.random()
    if u < 0.6:
        return float(rng.uniform(0.6, 1.0)), 0.0
    if u < 0.88:
        return float(rng.uniform(0.15, 0.45)), 0.0
    return float(rng.uniform(0.25, 0.5)), float(rng.uniform(0.4, 0.8))


# --- assembly ----------------------------------------------------------------------------------


def _frame(z_axis: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random rotation (3, 3) whose third column is ``z_axis``."""
    z = z_axis / np.linalg.norm(z_axis)
    helper = rng.normal(size=3)
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _attach(rng: np.random.Generator, base: trimesh.Trimesh, local: trimesh.Trimesh, size: float) -> np.ndarray:
    """Transform placing ``local`` (scaled by ``size``) on a random surface point of ``base``,
    its z axis along the surface normal, sunk a little into it."""
    point, face = trimesh.sample.sample_surface(base, 1, seed=int(rng.integers(2**31)))
    normal = base.face_normals[face[0]]
    extent = size * (local.bounds[1, 2] - local.bounds[0, 2])
    return part_transform(_frame(normal, rng), size, point[0] + normal * (0.35 * extent))


def _shapes(rng: np.random.Generator) -> list[tuple[trimesh.Trimesh, np.ndarray]]:
    """(local mesh, transform) of every part of one object, by archetype."""
    archetype = str(rng.choice(["vessel", "tool", "toy", "box", "composite"], p=[0.25, 0.2, 0.2, 0.15, 0.2]))
    if archetype == "vessel":
        kind, body = vessel(rng)
        parts = [(body, np.eye(4))]
        height = body.bounds[1, 2] - body.bounds[0, 2]
        if kind in ("cup", "can", "vase", "bottle") and rng.random() < 0.6:
            radius = body.vertices[:, :2].max() * 0.97
            arc = handle_arc(rng, height * rng.uniform(0.4, 0.7))
            parts.append((arc, part_transform(np.eye(3), 1.0, [radius, 0, rng.uniform(-0.1, 0.1) * height])))
        extras = int(rng.integers(0 if len(parts) > 1 else 1, 3))
    elif archetype == "tool":
        handle = lofted(rng)
        handle_length = rng.uniform(0.8, 1.4)
        parts = [(handle, part_transform(np.eye(3), [rng.uniform(0.5, 1), rng.uniform(0.5, 1), handle_length], 0))]
        head = flat_part(rng) if rng.random() < 0.6 else _SHAPES[str(rng.choice(["rounded_box", "primitive"]))](rng)
        head_size = rng.uniform(0.5, 1.1)
        head_extent = head_size * (head.bounds[1] - head.bounds[0]).max()
        rotation = (
            _frame(np.array([0, 0, 1.0]), rng)
            if rng.random() < 0.5
            else trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0])[:3, :3]
        )
        parts.append((head, part_transform(rotation, head_size, [0, 0, handle_length / 2 + 0.4 * head_extent])))
        extras = int(rng.integers(0, 2))
    elif archetype == "toy":
        parts = [(blob(rng), part_transform(_frame(rng.normal(size=3), rng), rng.uniform(0.8, 1.2), 0))]
        extras = int(rng.integers(1, 5))
    elif archetype == "box":
        parts = [(rounded_box(rng), np.eye(4))]
        extras = int(rng.integers(0, 4))
    else:
        parts = [
            (_SHAPES[str(rng.choice(sorted(_SHAPES)))](rng), part_transform(_frame(rng.normal(size=3), rng), 1.0, 0))
        ]
        extras = int(rng.integers(1, 6))
    extras = min(extras, 6 - len(parts))
    for _ in range(extras):
        base_local, base_transform = parts[int(rng.integers(len(parts)))]
        base = base_local.copy()
        base.apply_transform(base_transform)
        kind = str(rng.choice(["blob", "rounded_box", "primitive", "lofted", "flat"], p=[0.2, 0.25, 0.35, 0.1, 0.1]))
        local = _SHAPES[kind](rng)
        local.apply_scale(rng.uniform(0.5, 1.0, 3))
        parts.append((local, _attach(rng, base, local, rng.uniform(0.15, 0.5))))
    return parts


def make_object(rng: np.random.Generator, photos: list[np.ndarray]) -> list[Part]:
    """A random version-2 object (1-6 parts), centred and scaled to the unit sphere like version 1.

    ``photos``: RGB uint8 images for photographic textures (none: those become plain colours).
    """
    shapes = _shapes(rng)
    roughness, metallic = random_finish(rng)
    shared = random_texture(rng, photos) if rng.random() < 0.5 else None
    parts = []
    for local, transform in shapes:
        texture = shared if shared is not None else random_texture(rng, photos)
        parts.append(place_part(local, transform, texture, roughness, metallic)[1])
    return normalise(parts)
