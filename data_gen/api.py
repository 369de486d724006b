"""The public rendering functions for code outside data_gen (experiments, demos): procedural objects
and chosen viewpoints rendered and cropped exactly as a data_gen render job does.

    geometry = procedural_object(np.random.default_rng(seed))
    R, t = look_at_views(azimuth_deg, elevation_deg)
    crops = render_crops(geometry, R, t, crop_size=64, rng=rng)      # (V, S, S, 4) uint8 RGBA
"""

from __future__ import annotations

import numpy as np

from data_gen import cameras, job, procedural
from data_gen.job import Settings


def procedural_object(rng: np.random.Generator) -> list:
    """A random procedural object (a list of textured parts on the unit sphere), as data_gen's objects."""
    return procedural.make_object(rng)


def look_at_views(azimuth_deg, elevation_deg, distance: float = Settings.distance) -> tuple[np.ndarray, np.ndarray]:
    """Cameras at the given azimuths/elevations (V,) (z up, as data_gen's procedural objects), roll 0,
    looking at the origin from ``distance`` (data_gen's default): (R (V, 3, 3), t (V, 3))."""
    az, el = np.deg2rad(np.asarray(azimuth_deg, float)), np.deg2rad(np.asarray(elevation_deg, float))
    centres = distance * np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
    R = cameras.look_at(centres, np.array([0.0, 0.0, 1.0]))
    return R, -np.einsum("vij,vj->vi", R, centres)


def render_crops(
    geometry, R: np.ndarray, t: np.ndarray, crop_size: int, rng: np.random.Generator, settings: Settings | None = None
) -> np.ndarray:
    """Renders ``geometry`` from cameras (R (V, 3, 3), t (V, 3)) with random lighting from ``rng`` and
    crops each view as data_gen does (its intrinsics, full render size and crop box): (V, S, S, 4)
    uint8 RGBA, alpha the object mask. ``settings``: data_gen's defaults at ``crop_size`` when None."""
    settings = Settings(size=crop_size, procedural=1) if settings is None else settings
    return job.render_crops(settings, geometry, R, t, rng)[0]
