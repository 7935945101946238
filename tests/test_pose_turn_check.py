"""The turn check: a pose turned about the body z axis is turned back by the image's antennas."""

import numpy as np
import pytest

from jaxpose.data.synthetic import SyntheticGenerator
from jaxpose.data.tango import TANGO_LANDMARKS
from jaxpose.errors import JaxposeInputError
from jaxpose.geometry import quat_to_rotmat
from jaxpose.metrics.pose import rotation_error_rad
from jaxpose.pose.config import RefineConfig
from jaxpose.pose.turn_check import choose_turns, quarter_turns, turn_check, turn_contrasts

# Images of the synthetic set's test split at quarter resolution (480 x 300), 3.6 to 29 m away,
# the Earth behind half of them. In scenes 9 and 10 (side views) a turn's antennas fall on two
# of the true ones: there the contrast tells the truth from that turn by less than 2x.
SCENES = tuple(range(12))
AMBIGUOUS = (9, 10)


@pytest.fixture(scope="module")
def rendered():
    gen = SyntheticGenerator(seed=0, scale=0.25, n_train=10)
    scenes = [gen.scene("test", i) for i in SCENES]
    images = [gen.render(s) for s in scenes]
    q = np.stack([s.q for s in scenes])
    t = np.stack([s.t for s in scenes])
    return images, q, t, gen.camera


def test_quarter_turns_keep_the_corners_centre_and_compose():
    rng = np.random.default_rng(0)
    q = rng.standard_normal((5, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    t = rng.uniform(-1, 1, (5, 3)) + [0, 0, 10]
    qk, tk = quarter_turns(q, t, TANGO_LANDMARKS)
    centre = TANGO_LANDMARKS[:8].mean(0)
    R, Rk = np.asarray(quat_to_rotmat(q)), np.asarray(quat_to_rotmat(qk))
    np.testing.assert_allclose(np.einsum("bkij,j->bki", Rk, centre) + tk, (R @ centre + t)[:, None].repeat(4, 1),
                               atol=1e-12)
    np.testing.assert_allclose(Rk[:, 0], R, atol=1e-12)
    # Turn 1 twice is turn 2; every turn about the body z axis keeps that axis.
    q1, t1 = quarter_turns(qk[:, 1], tk[:, 1], TANGO_LANDMARKS)
    np.testing.assert_allclose(np.asarray(quat_to_rotmat(q1[:, 1])), Rk[:, 2], atol=1e-12)
    np.testing.assert_allclose(t1[:, 1], tk[:, 2], atol=1e-12)
    np.testing.assert_allclose(Rk[..., 2], R[:, None, :, 2].repeat(4, 1), atol=1e-12)
    angles = rotation_error_rad(qk[:, 0:1].repeat(4, 1), qk)
    np.testing.assert_allclose(angles, np.tile([0, np.pi / 2, np.pi, np.pi / 2], (5, 1)), atol=1e-7)


@pytest.mark.parametrize("turn", [1, 2, 3])
def test_a_turned_pose_is_turned_back(rendered, turn):
    images, q, t, camera = rendered
    qk, tk = quarter_turns(q, t, TANGO_LANDMARKS)
    q_out, t_out, chosen, contrast = turn_check(lambda j: images[j], qk[:, turn], tk[:, turn], TANGO_LANDMARKS,
                                                camera, ratio=2.0)
    back = chosen == (4 - turn) % 4
    clear = ~np.isin(SCENES, AMBIGUOUS)
    assert np.all(back[clear]), (chosen, contrast)
    np.testing.assert_allclose(rotation_error_rad(q[back], q_out[back]), 0, atol=1e-7)
    np.testing.assert_allclose(t_out[back], t[back], atol=1e-9)
    # Where the antennas say too little, the pose is kept, never turned to another wrong one.
    assert np.all(back | (chosen == 0)), chosen
    np.testing.assert_array_equal(q_out[chosen == 0], qk[chosen == 0, turn])


def test_the_true_pose_stays(rendered):
    images, q, t, camera = rendered
    q_out, t_out, chosen, contrast = turn_check(lambda j: images[j], q, t, TANGO_LANDMARKS, camera, ratio=2.0)
    assert np.all(chosen == 0), contrast
    np.testing.assert_array_equal(q_out, q)
    np.testing.assert_array_equal(t_out, t)
    assert np.all(contrast[:, 0] > np.max(contrast[:, 1:], axis=1)), contrast


def test_off_reads_nothing_and_unusable_poses_are_not_read(rendered):
    images, q, t, camera = rendered

    def no_reading(j):
        raise AssertionError(f"image {j} read")

    q_out, t_out, chosen, contrast = turn_check(no_reading, q, t, TANGO_LANDMARKS, camera, ratio=0.0)
    np.testing.assert_array_equal(q_out, q)
    assert not chosen.any() and np.isnan(contrast).all()

    read = []
    q_bad = q.copy()
    q_bad[1] = np.nan
    skip = np.zeros(len(q), bool)
    skip[2] = True
    _, _, contrast = turn_contrasts(lambda j: read.append(j) or images[j], q_bad, t, TANGO_LANDMARKS, camera, skip)
    assert read == [j for j in range(len(q)) if j not in (1, 2)]
    assert np.isnan(contrast[[1, 2]]).all() and np.isfinite(contrast[0]).all()
    q_out, _, chosen, _ = turn_check(lambda j: images[j], q_bad, t, TANGO_LANDMARKS, camera, ratio=2.0, skip=skip)
    assert chosen[1] == 0 and chosen[2] == 0 and np.isnan(q_out[1]).all()


@pytest.mark.parametrize(
    "contrast, ratio, expected",
    [
        ([10.0, 1.0, 1.0, 1.0], 2.0, 0),
        ([1.0, 1.0, 5.0, 3.0], 2.0, 2),
        ([1.0, 1.9, 1.0, 1.0], 2.0, 0),  # below the ratio
        ([1.0, 1.9, 1.0, 1.0], 1.5, 1),
        ([np.nan, 9.0, 1.0, 1.0], 2.0, 0),  # the pose's own antennas cannot be seen: no evidence against it
        ([1.0, np.nan, 3.0, np.nan], 2.0, 2),  # a turn whose antennas cannot be seen is not a candidate
        ([1.0, np.nan, np.nan, np.nan], 2.0, 0),
    ],
)
def test_choose_turns(contrast, ratio, expected):
    assert choose_turns(np.array([contrast]), ratio)[0] == expected


@pytest.mark.parametrize("ratio", [-1.0, 0.5, 0.999])
def test_the_ratio_is_zero_or_at_least_one(ratio):
    with pytest.raises(JaxposeInputError, match=r"pose.turn_check_ratio must be 0 \(off\) or >= 1"):
        RefineConfig(turn_check_ratio=ratio)
