"""estimates: how a retrieval head's scores and the regression become one rotation."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from effgrot_jax import estimates, rotations


def _rotation_about_z(deg):
    c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32)


def _rotation_about_x(deg):
    c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], np.float32)


REFS = jnp.asarray(np.stack([_rotation_about_x(a) for a in (0, 40, 80, 120, 160)]))


def test_each_estimate_on_a_constructed_case():
    # One query regressed at 75 deg; the head ranks the references 160 > 0 > 80 > 40 > 120.
    regressed = jnp.asarray(_rotation_about_x(75))[None]
    scores = jnp.asarray([[4.0, 1.0, 3.0, 0.0, 5.0]])
    combine = lambda name: np.asarray(estimates.combine(name, regressed, scores, REFS))[0]  # noqa: E731
    np.testing.assert_array_equal(combine("regression"), regressed[0])
    np.testing.assert_array_equal(combine("retrieval"), REFS[4])
    np.testing.assert_array_equal(combine("top3_by_regression"), REFS[2])  # of 160, 0, 80 the nearest to 75
    np.testing.assert_array_equal(combine("snapped"), REFS[2])  # within 30 deg of 75: only 80
    # REFS are 40 deg apart: not dense, so the regression; at 15 deg apart, the retrieval.
    np.testing.assert_array_equal(combine("dense_retrieval"), regressed[0])
    dense = jnp.asarray(np.stack([_rotation_about_x(a) for a in range(0, 135, 15)]))
    assert float(estimates.reference_spacing_deg(dense)) == pytest.approx(15.0, abs=1e-3)
    dense_scores = jnp.zeros((1, 9)).at[0, 7].set(1.0)
    out = estimates.combine("dense_retrieval", regressed, dense_scores, dense)
    np.testing.assert_array_equal(np.asarray(out)[0], dense[7])
    # checked_regression: retrieval only where dense and more than 30 deg from the regression.
    check = lambda reg, sc, refs: np.asarray(estimates.combine("checked_regression", reg, sc, refs))[0]  # noqa: E731
    np.testing.assert_array_equal(check(regressed, scores, REFS), regressed[0])  # 85 deg off, but not dense
    far_scores = jnp.zeros((1, 9)).at[0, 8].set(1.0)  # 120 deg: 45 from the regression, which is overruled
    np.testing.assert_array_equal(check(regressed, far_scores, dense), dense[8])
    near_scores = jnp.zeros((1, 9)).at[0, 6].set(1.0)  # 90 deg: 15 from the regression, which stays
    np.testing.assert_array_equal(check(regressed, near_scores, dense), regressed[0])
    far = jnp.asarray(_rotation_about_x(-100))[None]  # no reference within 30 deg: the regression stays
    np.testing.assert_array_equal(np.asarray(estimates.combine("snapped", far, scores, REFS))[0], far[0])


@pytest.mark.parametrize("estimate", estimates.ESTIMATES)
def test_estimates_jit_and_give_rotations(estimate):
    regressed = rotations.random_rotations(jax.random.key(0), (7,))
    scores = jax.random.normal(jax.random.key(1), (7, 5))
    out = jax.jit(estimates.combine, static_argnums=0)(estimate, regressed, scores, REFS)
    chex.assert_shape(out, (7, 3, 3))
    rotations.check_rotations(np.asarray(out), "out")


def test_bad_estimates_are_refused():
    with pytest.raises(ValueError, match="must be one of"):
        estimates.check_estimate("best")
    estimates.check_estimate("regression")
    assert [estimates.uses_scores(e) for e in estimates.ESTIMATES] == [False] + [True] * (len(estimates.ESTIMATES) - 1)
    with pytest.raises(ValueError, match="must be one of"):
        estimates.uses_scores("best")


def test_command_line_prints_the_spacing_of_fps_references(make_renders, capsys):
    data = make_renders(splits={"test": 2}, num_views=24)
    estimates.main([str(data), "--refs", "4,16"])
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(":")[0] for line in lines] == ["K=4", "K=16"]
    medians = [float(line.split("median ")[2].split(",")[0]) for line in lines]
    assert medians[0] > medians[1] > 0  # more references, closer together
    with pytest.raises(SystemExit, match="no objects in its 'val' split"):
        estimates.main([str(data), "--split", "val"])


def test_rolled_references_are_as_dense_as_their_views():
    views = np.asarray(rotations.random_rotations(jax.random.key(4), (12,)))
    rolled = np.concatenate([np.stack([_rotation_about_z(r) @ v for v in views]) for r in (0, -20, 20, 40)])
    spacing = float(estimates.reference_spacing_deg(jnp.asarray(views)))
    assert float(estimates.reference_spacing_deg(jnp.asarray(rolled))) == pytest.approx(spacing, abs=1e-3)
    assert float(estimates.reference_spacing_deg(jnp.asarray(views[:1]))) == np.inf


def test_an_estimate_is_kept_where_it_is_right_as_often_as_the_regression_on_labelled_views():
    dense = jnp.asarray(np.stack([_rotation_about_x(a) for a in range(0, 135, 15)]))  # 15 deg apart
    truth = jnp.asarray(np.stack([_rotation_about_x(75), _rotation_about_x(30)]))
    retrieved_far = jnp.zeros((2, 9)).at[0, 8].set(1.0).at[1, 5].set(1.0)  # 120 and 75 deg: 45 off each
    chosen = lambda regressed, scores: estimates.chosen_on_labelled(  # noqa: E731
        "checked_regression", regressed, scores, dense, truth
    )
    assert chosen(truth, retrieved_far) == "regression"  # the regression right, overruled wrongly
    lost = jnp.asarray(np.stack([_rotation_about_x(-60), _rotation_about_x(30)]))  # the first 135 deg off
    retrieved_right = jnp.zeros((2, 9)).at[0, 5].set(1.0).at[1, 2].set(1.0)  # 75 and 30 deg
    assert chosen(lost, retrieved_right) == "checked_regression"  # overruled rightly
    assert chosen(truth, retrieved_right) == "checked_regression"  # never overruled: a tie keeps it
    assert estimates.chosen_on_labelled("regression", lost, retrieved_right, dense, truth) == "regression"
    with pytest.raises(ValueError, match="must be one of"):
        estimates.chosen_on_labelled("nearest", truth, retrieved_far, dense, truth)


def test_only_dense_references_let_the_checked_estimates_differ_from_the_regression():
    dense = jnp.asarray(np.stack([_rotation_about_x(a) for a in range(0, 135, 15)]))
    assert estimates.differs_from_regression("checked_regression", dense)
    assert not estimates.differs_from_regression("checked_regression", REFS)  # 40 deg apart
    assert not estimates.differs_from_regression("regression", dense)
    assert estimates.differs_from_regression("retrieval", REFS)


def test_the_choice_counts_answers_right_up_to_the_objects_symmetries():
    dense = jnp.asarray(np.stack([_rotation_about_x(a) for a in range(0, 135, 15)]))
    truth = jnp.asarray(_rotation_about_x(75))[None]
    half_turn = jnp.asarray(np.stack([np.eye(3, dtype=np.float32), _rotation_about_x(180)]))
    regressed = truth @ half_turn[1]  # an equivalent pose: wrong plainly, right up to the half turn
    scores = jnp.zeros((1, 9)).at[0, 8].set(1.0)  # 120 deg: 45 off, and overruling
    assert estimates.chosen_on_labelled("checked_regression", regressed, scores, dense, truth) == "checked_regression"
    assert (
        estimates.chosen_on_labelled("checked_regression", regressed, scores, dense, truth, half_turn) == "regression"
    )
