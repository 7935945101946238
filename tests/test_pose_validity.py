"""The pose validity criteria (jaxpose.pose.validity): each check fails on its own bad case,
and NumPy and JAX give the same answers."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.bench_refine import SPEED_K, make_fold
from jaxpose.data.tango import TANGO_LANDMARKS
from jaxpose.geometry.host import project_np, quat_to_rotmat_np
from jaxpose.pose import RefineConfig
from jaxpose.pose.validity import CHECKS, gauss_newton_condition, image_spread_px, is_valid, validity_checks

CFG = RefineConfig()


@pytest.fixture(scope="module")
def image():
    f = make_fold(1, seed=30, outlier_rate=0.0)
    q, t, z = f["q_gt"][0], f["t_gt"][0], f["points2d"][0]
    P = TANGO_LANDMARKS @ quat_to_rotmat_np(q).T + t
    return P, t, z - project_np(q, t, TANGO_LANDMARKS, SPEED_K), z, np.ones(11, bool)


def _with(image, **changes):
    names = ("P", "t", "residuals", "points2d", "kept")
    return {**dict(zip(names, image)), **changes}


def _checks(args, config=CFG, xp=np):
    a = {k: v if xp is np else jnp.asarray(v) for k, v in args.items()}
    return validity_checks(a["P"], a["t"], a["residuals"], a["points2d"], xp.asarray(SPEED_K), a["kept"], config, xp)


def _failing(args, config=CFG):
    return {k for k, v in _checks(args, config).items() if not bool(v)}


def test_a_good_pose_passes_every_check(image):
    assert _failing(_with(image)) == set()
    P, t, r, z, kept = image
    assert bool(is_valid(P, t, r, z, SPEED_K, kept, CFG))


@pytest.mark.parametrize(
    "case, failing",
    [
        ("coincident", {"spread", "condition"}),
        ("collinear", {"spread", "condition"}),
        ("five_kept", {"points"}),
        ("nan_residual", {"points"}),  # a non-finite kept point is dropped from the count
        ("too_far", {"depth"}),
        ("behind", {"depth", "condition"}),
        ("large_residuals", {"rms"}),
        ("nan_translation", {"finite", "condition"}),
    ],
)
def test_each_bad_case_fails_its_check(image, case, failing):
    P, t, r, z, kept = image
    if case == "coincident":
        args = _with(image, points2d=np.tile(z[:1], (11, 1)), P=np.tile(P[:1], (11, 1)))
    elif case == "collinear":
        line = np.linspace(0, 1, 11)[:, None]
        args = _with(image, points2d=z[0] + line * (z[1] - z[0]), P=P[0] + line * (P[1] - P[0]))
    elif case == "five_kept":
        args = _with(image, kept=np.arange(11) < 5)
    elif case == "nan_residual":
        args = _with(image, residuals=np.where(np.arange(11)[:, None] < 6, np.nan, r))
    elif case == "too_far":
        args = _with(image, P=P + np.array([0, 0, 1000.0]), t=t + np.array([0, 0, 1000.0]))
    elif case == "behind":
        args = _with(image, P=P * np.array([1, 1, -1]), t=t * np.array([1, 1, -1]))
    elif case == "large_residuals":
        args = _with(image, residuals=r + 20.0)
    else:
        args = _with(image, t=np.full(3, np.nan))
    assert _failing(args) == failing


def test_numpy_and_jax_agree(image):
    P, t, r, z, kept = image
    cases = [_with(image), _with(image, kept=np.arange(11) < 5), _with(image, residuals=r + 20.0),
             _with(image, points2d=np.tile(z[:1], (11, 1)), P=np.tile(P[:1], (11, 1)))]
    for args in cases:
        a, b = _checks(args), jax.jit(lambda x: _checks(x, xp=jnp))(args)
        assert set(a) == set(CHECKS) and {k: bool(v) for k, v in a.items()} == {k: bool(v) for k, v in b.items()}
    np.testing.assert_allclose(float(jnp.asarray(gauss_newton_condition(jnp.asarray(P), jnp.asarray(t),
                                                                         jnp.asarray(SPEED_K), jnp.asarray(kept), jnp))),
                               gauss_newton_condition(P, t, SPEED_K, kept), rtol=1e-8)
    np.testing.assert_allclose(float(image_spread_px(jnp.asarray(z), jnp.asarray(kept), jnp)),
                               image_spread_px(z, kept), rtol=1e-12)


def test_thresholds_are_the_config_fields(image):
    P, t, r, z, kept = image
    spread = image_spread_px(z, kept)
    assert _failing(_with(image), dataclasses.replace(CFG, valid_min_spread_px=spread * 1.01)) == {"spread"}
    assert _failing(_with(image), dataclasses.replace(CFG, valid_max_depth_m=P[:, 2].max() * 0.99)) == {"depth"}
    assert _failing(_with(image), dataclasses.replace(CFG, valid_max_rms_px=1e-3)) == {"rms"}
    assert _failing(_with(image), dataclasses.replace(CFG, valid_max_condition=1.0)) == {"condition"}
    assert _failing(_with(image), dataclasses.replace(CFG, valid_min_points=12)) == {"points"}
