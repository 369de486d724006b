"""Procedural objects: composites of 2-5 textured primitives, reproducible from a random generator.

Each primitive (box, cylinder, cone, sphere, torus, capsule, star-shaped extrusion) gets a random
anisotropic size, orientation and placement touching the previous ones, and its own procedural
texture (stripes, checkers, noise or flat, plus random marks) mapped by box projection in the
primitive's own frame, so the texture moves with it. Off-centre parts and marks make most
objects asymmetric, so their appearance changes with the viewpoint.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np
import trimesh

TEXTURE_SIZE = 64
# Corner normals within this angle of their face normal are smoothed (spheres, tori); sharper
# edges (box edges, cylinder rims) stay crisp.
_SMOOTH_COS = np.cos(np.deg2rad(35.0))


class Part(NamedTuple):
    """One textured primitive, as unindexed triangles (M = 3 x faces corners)."""

    positions: np.ndarray  # (M, 3) float32
    normals: np.ndarray  # (M, 3) float32
    uvs: np.ndarray  # (M, 2) float32 in [0, 1]
    texture: np.ndarray  # (T, T, 3) uint8
    roughness: float
    metallic: float = 0.0


def _star_extrusion(rng: np.random.Generator) -> trimesh.Trimesh:
    """A prism over a random star-shaped polygon (fan-triangulated from its centre)."""
    n = int(rng.integers(5, 10))
    angles = np.sort(rng.uniform(0.0, 2.0 * np.pi, n))
    radii = rng.uniform(0.4, 1.0, n)
    ring = np.stack([radii * np.cos(angles), radii * np.sin(angles)], -1)
    verts2d = np.concatenate([np.zeros((1, 2)), ring])
    faces = np.array([[0, 1 + i, 1 + (i + 1) % n] for i in range(n)])
    mesh = trimesh.creation.extrude_triangulation(verts2d, faces, height=rng.uniform(0.3, 1.0))
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    return mesh


PRIMITIVES = {
    "box": lambda rng: trimesh.creation.box(),
    "cylinder": lambda rng: trimesh.creation.cylinder(radius=0.5, height=1.0, sections=24),
    "cone": lambda rng: trimesh.creation.cone(radius=0.5, height=1.0, sections=24),
    "sphere": lambda rng: trimesh.creation.icosphere(subdivisions=2, radius=0.5),
    "torus": lambda rng: trimesh.creation.torus(
        major_radius=0.5, minor_radius=rng.uniform(0.1, 0.25), major_sections=24, minor_sections=12
    ),
    "capsule": lambda rng: trimesh.creation.capsule(height=0.8, radius=0.3, count=[12, 12]),
    "extrusion": _star_extrusion,
}


def _random_colour(rng: np.random.Generator) -> np.ndarray:
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(60, 255), rng.uniform(60, 255)]]], np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32)


def procedural_texture(rng: np.random.Generator, size: int = TEXTURE_SIZE) -> np.ndarray:
    """A random (size, size, 3) uint8 texture: a two-colour pattern plus a few marks."""
    a, b = _random_colour(rng), _random_colour(rng)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    kind = rng.choice(["stripes", "checkers", "noise", "flat"])
    if kind == "stripes":
        theta = rng.uniform(0, np.pi)
        weight = (np.sin(2 * np.pi * rng.integers(2, 7) * (np.cos(theta) * xx + np.sin(theta) * yy)) > 0).astype(
            np.float32
        )
    elif kind == "checkers":
        cells = rng.integers(2, 6)
        weight = ((np.floor(xx * cells) + np.floor(yy * cells)) % 2).astype(np.float32)
    elif kind == "noise":
        coarse = rng.uniform(0, 1, (int(rng.integers(3, 8)),) * 2).astype(np.float32)
        weight = cv2.resize(coarse, (size, size), interpolation=cv2.INTER_CUBIC).clip(0, 1)
    else:
        weight = np.zeros((size, size), np.float32)
    image = a * (1 - weight[..., None]) + b * weight[..., None]
    for _ in range(int(rng.integers(1, 4))):
        colour = tuple(float(c) for c in _random_colour(rng))
        centre = tuple(int(c) for c in rng.integers(0, size, 2))
        extent = int(rng.integers(size // 16, size // 5))
        shape = rng.integers(0, 3)
        if shape == 0:
            cv2.circle(image, centre, extent, colour, -1)
        elif shape == 1:
            cv2.rectangle(image, centre, (centre[0] + extent, centre[1] + 2 * extent), colour, -1)
        else:
            end = tuple(int(c) for c in rng.integers(0, size, 2))
            cv2.line(image, centre, end, colour, max(1, extent // 3))
    return image.clip(0, 255).astype(np.uint8)


def _box_uvs(local_corners: np.ndarray, local_face_normals: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """Box projection: each face takes the two local axes its normal is most perpendicular to."""
    unit = (local_corners - bounds[0]) / np.maximum(bounds[1] - bounds[0], 1e-6)  # (F, 3, 3) in [0, 1]
    dominant = np.argmax(np.abs(local_face_normals), axis=-1)  # (F,)
    axes = np.array([[1, 2], [0, 2], [0, 1]])[dominant]  # (F, 2)
    return np.take_along_axis(unit, np.broadcast_to(axes[:, None, :], unit.shape[:2] + (2,)), axis=-1)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return trimesh.transformations.quaternion_matrix(q / np.linalg.norm(q))[:3, :3]


def _make_part(rng: np.random.Generator, anchor: np.ndarray, reach: float) -> tuple[trimesh.Trimesh, Part]:
    kind = rng.choice(sorted(PRIMITIVES))
    local = PRIMITIVES[kind](rng)
    scale = rng.uniform(0.3, 1.0, 3)
    rotation = _random_rotation(rng)
    direction = rng.normal(size=3)
    offset = anchor + reach * rng.uniform(0.3, 0.8) * direction / np.linalg.norm(direction)
    texture = procedural_texture(rng)
    transform = part_transform(rotation, scale, offset)
    return place_part(local, transform, texture, roughness=float(rng.uniform(0.4, 1.0)))


def part_transform(rotation: np.ndarray, scale, translation) -> np.ndarray:
    """The (4, 4) transform scaling a part by ``scale`` (a number or 3 per-axis factors), then turning it by
    ``rotation`` (3, 3) and moving it by ``translation`` (3,)."""
    transform = np.eye(4)
    transform[:3, :3] = rotation @ np.diag(np.broadcast_to(np.asarray(scale, float), (3,)))
    transform[:3, 3] = translation
    return transform


def place_part(
    local: trimesh.Trimesh, transform: np.ndarray, texture: np.ndarray, roughness: float, metallic: float = 0.0
) -> tuple[trimesh.Trimesh, Part]:
    """``local`` moved by ``transform`` (4, 4), with smoothed normals and box-projected UVs taken in
    its own frame (the texture moves with it). Returns (the placed mesh, its Part)."""
    placed = local.copy()
    placed.apply_transform(transform)
    faces = placed.faces
    face_normals = placed.face_normals[:, None, :]
    vertex_normals = placed.vertex_normals[faces]
    smooth = np.sum(vertex_normals * face_normals, axis=-1, keepdims=True) > _SMOOTH_COS
    normals = np.where(smooth, vertex_normals, face_normals)
    uvs = _box_uvs(local.vertices[faces], local.face_normals, local.bounds)
    part = Part(
        positions=placed.vertices[faces].reshape(-1, 3).astype(np.float32),
        normals=normals.reshape(-1, 3).astype(np.float32),
        uvs=uvs.reshape(-1, 2).astype(np.float32),
        texture=texture,
        roughness=roughness,
        metallic=metallic,
    )
    return placed, part


def make_object(rng: np.random.Generator) -> list[Part]:
    """A random composite of 2-5 textured primitives, centred and scaled to the unit sphere.

    Centre: the middle of the bounding box; scale: the farthest vertex at distance 1.
    """
    parts = []
    anchor = np.zeros(3)
    for _ in range(int(rng.integers(2, 6))):
        placed, part = _make_part(rng, anchor, reach=0.5)
        parts.append(part)
        anchor = placed.vertices[rng.integers(len(placed.vertices))]  # the next part touches this one
    return normalise(parts)


def normalise(parts: list[Part]) -> list[Part]:
    """Parts moved and scaled together: bounding-box centre at the origin, farthest vertex at 1."""
    points = np.concatenate([p.positions for p in parts])
    centre = (points.min(axis=0) + points.max(axis=0)) / 2
    radius = np.linalg.norm(points - centre, axis=-1).max()
    return [p._replace(positions=((p.positions - centre) / radius).astype(np.float32)) for p in parts]
