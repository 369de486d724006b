"""When in-plane rolled references are added: the references' roll spread and the policies."""

import jax
import numpy as np
import pytest

from data_gen.api import look_at_views
from effgrot_jax import inplane, rotations


def _rolled(R, max_roll_deg, seed=0):
    rolls = np.random.default_rng(seed).uniform(-max_roll_deg, max_roll_deg, len(R))
    return np.stack([np.asarray(rotations.inplane_rotation(np.deg2rad(a))) @ r for a, r in zip(rolls, R)])


def _views(elevations=(-80.0, 80.0), n=64, seed=0):
    rng = np.random.default_rng(seed)
    return look_at_views(rng.uniform(0, 360, n), rng.uniform(*elevations, n))[0]


def test_upright_views_have_no_roll_spread_in_any_object_frame():
    tabletop, sphere = _views((0.0, 60.0)), _views()
    assert inplane.roll_spread_deg(tabletop) < 0.01 and inplane.roll_spread_deg(sphere) < 0.01
    # A user's object frame need not have z up: every view right-multiplied by one rotation.
    frame = np.asarray(rotations.random_rotations(jax.random.key(0)))
    assert inplane.roll_spread_deg(sphere @ frame) < 0.01


def test_camera_roll_shows_in_the_spread():
    views = _views()
    assert inplane.roll_spread_deg(_rolled(views, 5.0)) < inplane.UPRIGHT_DEG / 2  # a hand-held camera held upright
    assert inplane.roll_spread_deg(_rolled(views, 30.0)) > inplane.UPRIGHT_DEG  # roll +-30 deg, as the sphere test sets
    random = np.asarray(rotations.random_rotations(jax.random.key(1), (16,)))
    assert inplane.roll_spread_deg(random) > 2 * inplane.UPRIGHT_DEG


def test_policies():
    upright, rolled = _views(), _rolled(_views(), 30.0)
    assert [inplane.wants_rolls(p, upright) for p in inplane.POLICIES] == [False, True, False]
    assert [inplane.wants_rolls(p, rolled) for p in inplane.POLICIES] == [False, True, True]
    with pytest.raises(ValueError, match="policy must be one of"):
        inplane.wants_rolls("sometimes", upright)
