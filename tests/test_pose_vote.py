"""The attitude vote among an image's poses (jaxpose.pose.vote)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxpose.config import load_config
from jaxpose.errors import JaxposeInputError
from jaxpose.pose.vote import attitude_vote

TOL = 0.3


def quats(rotvecs) -> np.ndarray:
    return Rotation.from_rotvec(np.asarray(rotvecs, float)).as_quat(scalar_first=True)


# A pooled pose, and voters 0.1 rad from each other a half turn about z away from it.
TRUTH = [0.0, 0.0, 0.0]
NEAR = [0.1, 0.0, 0.0]
TURNED = [0.0, 0.0, np.pi]
TURNED_NEAR = [0.05, 0.05, np.pi]


@pytest.mark.parametrize(
    "poses,weight,want",
    [
        ([TRUTH, TURNED, TURNED_NEAR], [11, 8, 8], 1),  # 16 against 11: the first turned voter
        ([TRUTH, TURNED, TURNED_NEAR], [11, 5, 6], 0),  # 11 against 11: a tie keeps the pooled pose
        ([TRUTH, TURNED, NEAR, TURNED_NEAR], [11, 8, 6, 8], 0),  # 17 against 16
        ([TRUTH, NEAR, TURNED], [11, 4, 20], 2),  # one voter outweighs the rest
        # The voters 0.25 rad to either side of the last one are 0.5 apart: 14, 14 and 21 for it.
        ([TURNED, [0.25, 0.0, 0.0], [-0.25, 0.0, 0.0], TRUTH], [11, 7, 7, 7], 3),
        # A voter without inliers gets no support, though its neighbours' would outweigh the pooled pose.
        ([TRUTH, TURNED, TURNED_NEAR, TURNED], [11, 0, 10, 10], 2),
        ([TRUTH, TURNED, TURNED_NEAR], [11, 0, 0], 0),
    ],
)
def test_the_pose_with_the_most_support_wins_and_the_pooled_one_keeps_ties(poses, weight, want):
    q = jnp.asarray(quats(poses)[None])
    assert int(attitude_vote(q, jnp.asarray([weight], float), TOL)[0]) == want


def test_q_and_minus_q_are_one_attitude_and_a_nan_pose_neither_gives_nor_gets_support():
    q = quats([TRUTH, TURNED, TURNED_NEAR])
    q[2] = -q[2]
    assert int(attitude_vote(jnp.asarray(q[None]), jnp.asarray([[11.0, 8.0, 8.0]]), TOL)[0]) == 1
    q[1] = np.nan
    assert int(attitude_vote(jnp.asarray(q[None]), jnp.asarray([[11.0, 8.0, 8.0]]), TOL)[0]) == 0
    q[0] = np.nan  # no pooled pose: the voter with support wins
    assert int(attitude_vote(jnp.asarray(q[None]), jnp.asarray([[11.0, 8.0, 8.0]]), TOL)[0]) == 2


def test_a_batch_is_voted_image_by_image_under_jit():
    rng = np.random.default_rng(0)
    q = np.stack([quats(rng.normal(size=(4, 3))) for _ in range(16)])
    w = rng.integers(0, 12, size=(16, 4)).astype(float)
    batched = jax.jit(attitude_vote, static_argnums=2)(jnp.asarray(q), jnp.asarray(w), TOL)
    single = [int(attitude_vote(jnp.asarray(q[i : i + 1]), jnp.asarray(w[i : i + 1]), TOL)[0]) for i in range(16)]
    np.testing.assert_array_equal(batched, single)


@pytest.mark.parametrize("value", [0.0, -0.3, float("nan")])
def test_the_vote_tolerance_must_be_positive(value):
    with pytest.raises(JaxposeInputError, match="pose.vote_tol_rad must be > 0"):
        load_config(overrides=[f"pose.vote_tol_rad={value}"])
