"""Scores on hand-computed cases, and the submission CSV through the scorer."""

import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import score as score_cli
from jaxpose.errors import JaxposeInputError
from jaxpose.metrics import (
    box_iou,
    iou_report,
    kpec_score,
    pose_report,
    read_submission,
    rotation_error_deg,
    rotation_error_rad,
    spec2021_score,
    translation_error,
    translation_score,
    write_submission,
)

ID = np.array([1.0, 0.0, 0.0, 0.0])


def rot_about(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    h = np.radians(deg) / 2
    return np.concatenate([[np.cos(h)], np.sin(h) * axis])


def test_identity_scores_zero():
    t = np.array([0.1, 0.2, 7.0])
    assert float(kpec_score(ID, t, ID, t)) == 0.0
    assert float(rotation_error_deg(ID, ID)) == 0.0
    assert float(translation_error(t, t)) == 0.0


def test_ninety_degrees_is_half_pi():
    q = rot_about([0, 1, 0], 90)
    np.testing.assert_allclose(rotation_error_rad(ID, q), np.pi / 2, atol=1e-14)
    np.testing.assert_allclose(rotation_error_deg(q, ID), 90.0, atol=1e-12)


def test_matches_paper_arccos_formula():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(2, 50, 4))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    z = np.abs(np.sum(a * b, axis=1))  # real part of a * conj(b)
    np.testing.assert_allclose(rotation_error_rad(a, b), 2 * np.arccos(z), atol=1e-7)


def test_q_and_minus_q_score_the_same():
    q = rot_about([1, 2, 3], 37)
    q_est = rot_about([1, 2, 2.9], 36)
    t = np.array([0.0, 0.0, 5.0])
    assert float(kpec_score(q, t, q_est, t)) == pytest.approx(float(kpec_score(q, t, -q_est, t)), abs=1e-14)
    assert float(rotation_error_rad(q, -q)) == pytest.approx(0.0, abs=1e-7)


def test_translation_score_is_relative():
    t_gt, t = np.array([0.0, 0.0, 10.0]), np.array([0.3, 0.0, 10.4])
    np.testing.assert_allclose(translation_score(t_gt, t), 0.05, atol=1e-15)
    np.testing.assert_allclose(translation_error(t_gt, t), 0.5, atol=1e-15)


def test_spec2021_thresholds():
    t_gt = np.array([0.0, 0.0, 10.0])
    below_t, above_t = t_gt + [0.02, 0, 0], t_gt + [0.025, 0, 0]  # S_T 2e-3 / 2.5e-3
    q_below, q_above = rot_about([0, 0, 1], 0.16), rot_about([0, 0, 1], 0.18)
    assert float(spec2021_score(ID, t_gt, q_below, below_t)) == 0.0
    np.testing.assert_allclose(spec2021_score(ID, t_gt, q_above, below_t), np.radians(0.18), rtol=1e-9)
    np.testing.assert_allclose(spec2021_score(ID, t_gt, q_below, above_t), 2.5e-3, rtol=1e-9)
    # The KPEC score does not threshold.
    np.testing.assert_allclose(kpec_score(ID, t_gt, q_below, below_t), np.radians(0.16) + 2e-3, rtol=1e-9)


def test_gradient_finite_at_perfect_pose():
    t = jnp.array([0.1, 0.2, 7.0])
    g = jax.grad(lambda q, tt: kpec_score(jnp.asarray(ID), t, q, tt), argnums=(0, 1))(jnp.asarray(ID), t)
    assert all(np.all(np.isfinite(x)) for x in g)


def test_box_iou_cases():
    a = jnp.array([0.0, 0.0, 10.0, 10.0])
    assert float(box_iou(a, a)) == 1.0
    assert float(box_iou(a, jnp.array([5.0, 0.0, 15.0, 10.0]))) == pytest.approx(50 / 150)
    assert float(box_iou(a, jnp.array([20.0, 20.0, 30.0, 30.0]))) == 0.0
    assert float(box_iou(jnp.zeros(4), jnp.zeros(4))) == 0.0


def test_pose_report_means_and_medians():
    q_gt = np.stack([ID, ID, ID])
    q = np.stack([ID, rot_about([1, 0, 0], 2), rot_about([1, 0, 0], 10)])
    t_gt = np.tile([0.0, 0.0, 10.0], (3, 1))
    t = t_gt + np.array([[0, 0, 0], [0.1, 0, 0], [0, 0, -1.0]])
    r = pose_report(q_gt, t_gt, q, t)
    assert r["E_R_deg_mean"] == pytest.approx(4.0)
    assert r["E_R_deg_median"] == pytest.approx(2.0)
    assert r["E_T_m_median"] == pytest.approx(0.1)
    assert r["t_abs_m_mean"] == pytest.approx([0.1 / 3, 0.0, 1 / 3])
    assert r["S"] == pytest.approx(np.mean(np.radians([0, 2, 10]) + [0, 0.01, 0.1]))


def _labels(path, names, q, t):
    path.write_text(json.dumps([
        {"filename": n, "q_vbs2tango": qi.tolist(), "r_Vo2To_vbs_true": ti.tolist()} for n, qi, ti in zip(names, q, t)
    ]))


def test_csv_round_trip_through_scorer(tmp_path):
    rng = np.random.default_rng(1)
    names = [f"img{i:06d}.jpg" for i in range(1, 6)]
    q_gt = rng.normal(size=(5, 4))
    q_gt /= np.linalg.norm(q_gt, axis=1, keepdims=True)
    t_gt = np.column_stack([rng.normal(size=(5, 2)), rng.uniform(5, 20, 5)])
    q_est = q_gt + 0.01 * rng.normal(size=(5, 4))
    q_est /= np.linalg.norm(q_est, axis=1, keepdims=True)
    t_est = t_gt + 0.05 * rng.normal(size=(5, 3))
    _labels(tmp_path / "gt.json", names, q_gt, t_gt)
    # Rows in another order, with -q for one image and an extra (real_test) row.
    order = [3, 0, 4, 1, 2]
    q_rows = q_est[order].copy()
    q_rows[0] *= -1
    write_submission(tmp_path / "sub.csv", [names[i] for i in order] + ["img999999.jpg"],
                     np.vstack([q_rows, ID]), np.vstack([t_est[order], [0, 0, 1.0]]))
    back = read_submission(tmp_path / "sub.csv")
    np.testing.assert_allclose(back[names[1]][1], t_est[1], rtol=1e-15)
    # The command as a user runs it (the tests' float64 default is not set there).
    run = subprocess.run([sys.executable, "-m", "experiments.score", "--gt", str(tmp_path / "gt.json"),
                          "--pred", str(tmp_path / "sub.csv")], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).parents[1])
    out = json.loads(run.stdout.strip().splitlines()[-1])
    expected = pose_report(q_gt, t_gt, q_est, t_est)
    assert out["S"] == pytest.approx(expected["S"], rel=1e-12)
    assert out["n_images"] == 5 and out["n_unscored_rows"] == 1


@pytest.mark.parametrize(
    "content, message",
    [
        ("img1.jpg,1,0,0,0,0,0\n", "expected 8 columns"),
        ("img1.jpg,1,0,0,x,0,0,5\n", "not numbers"),
        ("img1.jpg,1,0,0,0,0,0,nan\n", "non-finite"),
        ("img1.jpg,1,0,0,0,0,0,5\nimg1.jpg,1,0,0,0,0,0,5\n", "appears twice"),
    ],
)
def test_bad_submission_rows_are_named(tmp_path, content, message):
    (tmp_path / "s.csv").write_text(content)
    with pytest.raises(JaxposeInputError, match=message) as e:
        read_submission(tmp_path / "s.csv")
    assert "s.csv:" in str(e.value)


def test_scorer_reports_missing_predictions(tmp_path, capsys):
    _labels(tmp_path / "gt.json", ["a.jpg", "b.jpg"], np.stack([ID, ID]), np.array([[0, 0, 5.0], [0, 0, 6.0]]))
    write_submission(tmp_path / "sub.csv", ["a.jpg"], ID[None], np.array([[0, 0, 5.0]]))
    assert score_cli.main(["--gt", str(tmp_path / "gt.json"), "--pred", str(tmp_path / "sub.csv")]) == 2
    assert "b.jpg" in capsys.readouterr().err


def test_writer_refuses_nan(tmp_path):
    with pytest.raises(JaxposeInputError, match="non-finite pose for 'a.jpg'"):
        write_submission(tmp_path / "s.csv", ["a.jpg"], np.array([[np.nan, 0, 0, 0]]), np.array([[0, 0, 5.0]]))
    assert not (tmp_path / "s.csv").exists()


def test_reports_of_no_images_are_errors_not_nans():
    with pytest.raises(JaxposeInputError, match="pose_report: no images"):
        pose_report(np.zeros((0, 4)), np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 3)))
    with pytest.raises(JaxposeInputError, match="iou_report: no boxes"):
        iou_report(np.zeros((0, 4)), np.zeros((0, 4)))


def test_pose_report_medians_of_scores():
    q_gt = np.stack([ID] * 3)
    q = np.stack([ID, rot_about([0, 0, 1], 1), rot_about([0, 0, 1], 5)])
    t = np.tile([0.0, 0.0, 10.0], (3, 1))
    r = pose_report(q_gt, t, q, t)
    assert r["S_R_median"] == pytest.approx(np.radians(1)) and r["S_T_median"] == 0.0
    assert r["S_spec2021_median"] == pytest.approx(np.radians(1))
