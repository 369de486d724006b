"""Procedural objects, version 3: machined assemblies of boxes, plates, rods, pins and discs.

A body (a sharp box, most often bar-like, a drum or disc, a rounded box or an L-shaped bracket) carries parts set at
right angles on the faces of the parts before it: pins and rods standing out of a face, axles and
square bars through a part, plates, blocks and discs on a face. Every part is turned by a multiple of 90 degrees
about the face's normal, so the objects are boxy, carry thin features and are mostly asymmetric:
their shape, not their paint, tells their orientation. Materials and finishes are version 2's; 70%
of the objects use one material for every part.
"""

from __future__ import annotations

import numpy as np
import trimesh

from data_gen.procedural import Part, normalise, part_transform, place_part
from data_gen.procedural_v2 import random_finish, random_texture, rounded_box

_SINK = 0.02  # how far an attached part reaches into the face it stands on
_CYLINDER_SECTIONS = 20


def _box(extents) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=np.asarray(extents, float))


def _cylinder(radius: float, length: float) -> trimesh.Trimesh:
    """A cylinder along z, centred on the origin."""
    return trimesh.creation.cylinder(radius=radius, height=length, sections=_CYLINDER_SECTIONS)


def _body(rng: np.random.Generator) -> list[tuple[trimesh.Trimesh, np.ndarray, bool]]:
    """(local mesh, transform, whether its sides are round) of the body's one or two parts."""
    kind = str(rng.choice(["box", "drum", "rounded_box", "bracket"], p=[0.45, 0.2, 0.15, 0.2]))
    if kind == "box":
        return [(_box(rng.permutation([rng.uniform(0.6, 1.4), *rng.uniform(0.15, 0.7, 2)])), np.eye(4), False)]
    if kind == "drum":  # a disc when short, a drum when long
        return [(_cylinder(rng.uniform(0.2, 0.6), rng.uniform(0.08, 1.0)), np.eye(4), True)]
    if kind == "rounded_box":
        return [(rounded_box(rng), np.eye(4), False)]
    thickness = rng.uniform(0.06, 0.2)
    base = rng.uniform([0.5, 0.3], [1.2, 0.9])
    upright = rng.uniform(0.3, 1.0)
    return [
        (_box([base[0], base[1], thickness]), np.eye(4), False),
        (
            _box([thickness, base[1], upright]),
            part_transform(np.eye(3), 1.0, [(thickness - base[0]) / 2, 0.0, (upright + thickness) / 2 - _SINK]),
            False,
        ),
    ]


def _face_frame(rng: np.random.Generator, axis: int, sign: float) -> np.ndarray:
    """A rotation (3, 3) whose z column is ``sign`` times local axis ``axis``, turned 0/90/180/270 deg about it."""
    z = np.zeros(3)
    z[axis] = sign
    x = np.zeros(3)
    x[(axis + 1) % 3] = 1.0
    y = np.cross(z, x)
    turn = int(rng.integers(4))
    c, s = [1, 0, -1, 0][turn], [0, 1, 0, -1][turn]
    return np.stack([c * x + s * y, -s * x + c * y, z], axis=1)


def _attachment(rng: np.random.Generator, base: trimesh.Trimesh, round_sides: bool):
    """(local mesh, transform in ``base``'s frame, round) of one part set on a face of ``base``."""
    lo, hi = base.bounds
    axis, sign = int(rng.integers(3)), float(rng.choice([-1.0, 1.0]))
    point = (lo + hi) / 2 + rng.uniform(-0.35, 0.35, 3) * (hi - lo)
    if round_sides and axis != 2:  # on a drum's curved side: at its widest, along its length
        point[1 - axis] = 0.0
    point[axis] = hi[axis] if sign > 0 else lo[axis]
    rotation = _face_frame(rng, axis, sign)
    normal = rotation[:, 2]
    kind = str(rng.choice(["pin", "axle", "bar", "plate", "block", "disc"], p=[0.25, 0.1, 0.25, 0.15, 0.15, 0.1]))
    if kind in ("axle", "bar"):  # through the part, out of both faces
        length = (hi - lo)[axis] + 2 * rng.uniform(0.1, 0.6)
        point[axis] = (lo + hi)[axis] / 2
        if kind == "axle":
            return _cylinder(rng.uniform(0.03, 0.07), length), part_transform(rotation, 1.0, point), True
        return _box([*rng.uniform(0.1, 0.35, 2), length]), part_transform(rotation, 1.0, point), False
    if kind == "pin":
        radius, height = rng.uniform(0.03, 0.08), rng.uniform(0.15, 0.6)
        mesh, round_part = _cylinder(radius, height), True
    elif kind == "disc":
        radius, height = rng.uniform(0.1, 0.3), rng.uniform(0.03, 0.12)
        mesh, round_part = _cylinder(radius, height), True
    elif kind == "plate":
        height = rng.uniform(0.03, 0.08)
        mesh, round_part = _box([*rng.uniform(0.2, 0.8, 2), height]), False
    else:
        extents = rng.uniform(0.15, 0.5, 3)
        height = extents[2]
        mesh, round_part = _box(extents), False
    return mesh, part_transform(rotation, 1.0, point + normal * (height / 2 - _SINK)), round_part


def make_object(rng: np.random.Generator, photos: list[np.ndarray]) -> list[Part]:
    """A random version-3 object (2-6 parts), centred and scaled to the unit sphere like versions 1 and 2.

    ``photos``: RGB uint8 images for photographic textures (none: those become plain colours).
    """
    shapes = _body(rng)
    for _ in range(int(rng.integers(1, 7 - len(shapes)))):
        base, base_transform, round_sides = shapes[int(rng.integers(len(shapes)))]
        mesh, transform, round_part = _attachment(rng, base, round_sides)
        shapes.append((mesh, base_transform @ transform, round_part))
    roughness, metallic = random_finish(rng)
    shared = random_texture(rng, photos) if rng.random() < 0.7 else None
    parts = []
    for local, transform, _ in shapes:
        texture = shared if shared is not None else random_texture(rng, photos)
        parts.append(place_part(local, transform, texture, roughness, metallic)[1])
    return normalise(parts)
