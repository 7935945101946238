"""Triangulation of the landmark model, ground-truth landmarks and boxes."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from experiments import triangulate as triangulate_cli
from jaxpose.data.tango import LANDMARK_NAMES, TANGO_LANDMARKS
from jaxpose.errors import JaxposeInputError
from jaxpose.geometry import Camera, project, quat_normalize
from jaxpose.landmarks import (
    Annotations,
    landmark_boxes,
    project_landmarks,
    read_annotations,
    read_landmarks,
    triangulate,
    triangulate_linear,
    write_landmarks,
)


def close_up_views(n_views, seed, camera, distance=(4.0, 6.0)):
    """Random attitudes at close range with every landmark in frame, like hand-picked close-ups."""
    rng = np.random.default_rng(seed)
    qs, ts = [], []
    while len(qs) < n_views:
        q = np.asarray(quat_normalize(jnp.asarray(rng.normal(size=4))))
        t = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(*distance)])
        uv, vis = project_landmarks(TANGO_LANDMARKS, jnp.asarray(q[None]), jnp.asarray(t[None]), camera)
        if bool(np.all(vis)):
            qs.append(q)
            ts.append(t)
    return np.stack(qs), np.stack(ts)


def annotate(q, t, camera, noise_px, seed):
    uv = np.asarray(project(jnp.asarray(q), jnp.asarray(t), jnp.broadcast_to(TANGO_LANDMARKS, (len(q), 11, 3)), camera))
    z = uv + noise_px * np.random.default_rng(seed).normal(size=uv.shape)
    names = tuple(f"img{j:06d}.jpg" for j in range(len(q)))
    return Annotations(LANDMARK_NAMES, names, z, np.ones(z.shape[:2], bool))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_triangulation_recovers_model_within_5mm(seed):
    # The paper's setting: 9 close-up SPEED images (full resolution), clicks with 1 px noise.
    cam = Camera.speed()
    q, t = close_up_views(9, seed, cam)
    ann = annotate(q, t, cam, 1.0, seed)
    lm = triangulate(ann, q, t, cam)
    err_mm = 1000 * np.linalg.norm(lm.points - TANGO_LANDMARKS, axis=1)
    assert err_mm.max() < 5.0, err_mm
    # The residual RMS estimates the click noise (2D, so ~sqrt(2) px, less the fitted dof).
    assert 0.8 < np.mean(lm.rms_px) < 1.6
    np.testing.assert_array_equal(lm.n_views, 9)


def test_noiseless_is_exact_and_dlt_is_close():
    cam = Camera.speed().scaled(0.25)
    q, t = close_up_views(4, 7, cam, distance=(3.0, 4.0))
    ann = annotate(q, t, cam, 0.0, 0)
    X0 = triangulate_linear(ann, q, t, cam)
    np.testing.assert_allclose(X0, TANGO_LANDMARKS, atol=1e-9)
    lm = triangulate(ann, q, t, cam)
    np.testing.assert_allclose(lm.points, TANGO_LANDMARKS, atol=1e-9)
    assert lm.rms_px.max() < 1e-6


def test_distortion_is_modelled():
    cam = Camera(K=Camera.speed().K, dist=np.array([-0.2, 0.4, 0.001, -0.001, -0.5]), width=1920, height=1200)
    q, t = close_up_views(6, 3, cam)
    ann = annotate(q, t, cam, 0.0, 0)
    np.testing.assert_allclose(triangulate(ann, q, t, cam).points, TANGO_LANDMARKS, atol=1e-7)


def test_missing_views_are_masked():
    cam = Camera.speed()
    q, t = close_up_views(5, 4, cam)
    ann = annotate(q, t, cam, 0.0, 0)
    mask = ann.mask.copy()
    mask[:3, 8] = False  # antenna_0 seen in two views only
    pts = np.where(mask[..., None], ann.points, np.nan)
    lm = triangulate(Annotations(ann.names, ann.filenames, pts, mask), q, t, cam)
    assert lm.n_views[8] == 2
    np.testing.assert_allclose(lm.points, TANGO_LANDMARKS, atol=1e-8)


def test_one_view_is_an_error_naming_the_landmark():
    cam = Camera.speed()
    q, t = close_up_views(3, 5, cam)
    ann = annotate(q, t, cam, 0.5, 0)
    mask = ann.mask.copy()
    mask[1:, 9] = False
    with pytest.raises(JaxposeInputError, match=r"landmark 9 \(antenna_1\): annotated in 1 image\(s\); triangulation needs 2"):
        triangulate(Annotations(ann.names, ann.filenames, ann.points, mask), q, t, cam)


def test_degenerate_geometry_is_an_error_naming_the_landmark():
    # Three views from the same camera position: the rays coincide, depth is unobservable.
    cam = Camera.speed()
    q, t = close_up_views(1, 6, cam)
    q, t = np.repeat(q, 3, 0), np.repeat(t, 3, 0)
    ann = annotate(q, t, cam, 0.3, 0)
    with pytest.raises(JaxposeInputError, match=r"landmark 0 \(panel_0\): degenerate geometry"):
        triangulate(ann, q, t, cam)


def _write_annotation_file(path, ann, size=(1920, 1200)):
    path.write_text(json.dumps({
        "landmark_names": list(ann.names),
        "image_size": list(size),
        "annotations": [
            {"filename": f, "points": [p.tolist() if m else None for p, m in zip(pts, mask)]}
            for f, pts, mask in zip(ann.filenames, ann.points, ann.mask)
        ],
    }))


def test_annotation_file_round_trip(tmp_path):
    cam = Camera.speed()
    q, t = close_up_views(2, 8, cam)
    ann = annotate(q, t, cam, 1.0, 0)
    mask = ann.mask.copy()
    mask[0, 3] = False
    _write_annotation_file(tmp_path / "a.json", Annotations(ann.names, ann.filenames, ann.points, mask))
    back = read_annotations(tmp_path / "a.json")
    np.testing.assert_array_equal(back.mask, mask)
    np.testing.assert_allclose(back.points[mask], ann.points[mask])
    assert np.isnan(back.points[0, 3]).all() and back.filenames == ann.filenames


@pytest.mark.parametrize(
    "content, message",
    [
        ("{", "malformed JSON"),
        ('{"annotations": []}', "missing key 'landmark_names'"),
        ('{"landmark_names": ["a", "b"], "annotations": []}', "no annotations"),
        ('{"landmark_names": ["a", "b"], "annotations": [{"filename": "x.jpg", "points": [[1, 2]]}]}',
         r"annotation 0 \(x.jpg\): expected 2 points"),
        ('{"landmark_names": ["a", "b"], "annotations": [{"filename": "x.jpg", "points": [[1, 2], [3]]}]}',
         r"annotation 0 \(x.jpg\): point 1 \(b\) is not \[u, v\]"),
        ('{"landmark_names": ["a"], "annotations": [{"points": [[1, 2]]}]}', "needs keys 'filename' and 'points'"),
    ],
)
def test_bad_annotation_files(tmp_path, content, message):
    (tmp_path / "a.json").write_text(content)
    with pytest.raises(JaxposeInputError, match=message):
        read_annotations(tmp_path / "a.json")


def test_landmarks_file_round_trip_and_errors(tmp_path):
    cam = Camera.speed()
    q, t = close_up_views(3, 9, cam)
    lm = triangulate(annotate(q, t, cam, 1.0, 0), q, t, cam)
    write_landmarks(tmp_path / "landmarks.json", lm)
    back = read_landmarks(tmp_path / "landmarks.json")
    np.testing.assert_array_equal(back.points, lm.points)
    assert back.names == LANDMARK_NAMES
    (tmp_path / "bad.json").write_text('{"names": ["a"], "points_m": [[1, 2]]}')
    with pytest.raises(JaxposeInputError, match="one \\[x, y, z\\] per name"):
        read_landmarks(tmp_path / "bad.json")


def test_triangulate_cli(tmp_path, capsys):
    cam = Camera.speed()
    q, t = close_up_views(9, 11, cam)
    ann = annotate(q, t, cam, 1.0, 1)
    root = tmp_path / "speed"
    root.mkdir()
    labels = [{"filename": f, "q_vbs2tango": qi.tolist(), "r_Vo2To_vbs_true": ti.tolist()} for f, qi, ti in zip(ann.filenames, q, t)]
    extra = {"filename": "img999999.jpg", "q_vbs2tango": [1, 0, 0, 0], "r_Vo2To_vbs_true": [0, 0, 9.0]}
    (root / "train.json").write_text(json.dumps([extra] + labels))
    _write_annotation_file(root / "landmarks_2d.json", ann)
    out = tmp_path / "run" / "landmarks.json"
    assert triangulate_cli.main(["--set", f"data.root={root}", "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["n_images"] == 9 and summary["n_landmarks"] == 11
    lm = read_landmarks(out)
    assert 1000 * np.abs(lm.points - TANGO_LANDMARKS).max() < 5.0
    # An annotated image that is not in the training labels is named.
    (root / "train.json").write_text(json.dumps(labels[1:]))
    assert triangulate_cli.main(["--set", f"data.root={root}", "--out", str(out)]) == 2
    assert ann.filenames[0] in capsys.readouterr().err


def test_ground_truth_landmarks_and_visibility():
    cam = Camera.speed().scaled(0.25)
    q = jnp.array([[1.0, 0, 0, 0], [1.0, 0, 0, 0]])
    # Second image: satellite shifted so that the +x side leaves the frame.
    t = jnp.array([[0.0, 0.0, 8.0], [2.9, 0.0, 8.0]])
    uv, vis = project_landmarks(TANGO_LANDMARKS, q, t, cam)
    assert uv.shape == (2, 11, 2) and bool(vis[0].all())
    u = np.asarray(uv[1, :, 0])
    np.testing.assert_array_equal(np.asarray(vis[1]), u < cam.width - 0.5)
    assert 0 < int(vis[1].sum()) < 11


def test_boxes_relaxed_and_clipped():
    cam = Camera(K=np.eye(3), dist=np.zeros(5), width=100, height=50)
    uv = jnp.array([[[10.0, 10.0], [30.0, 20.0], [20.0, 15.0]], [[90.0, -20.0], [120.0, 30.0], [95.0, 0.0]]])
    boxes = np.asarray(landmark_boxes(uv, cam, margin=0.1))
    np.testing.assert_allclose(boxes[0], [8.0, 9.0, 32.0, 21.0])
    np.testing.assert_allclose(boxes[1], [87.0, -0.5, 99.5, 35.0])


def test_triangulation_from_the_synthetic_set(tmp_path, capsys):
    """The generator's simulated annotations (9 close-ups, 1 px clicks at full resolution)
    triangulate to within 5 mm of the model the images were rendered from."""
    from jaxpose.data.synthetic import write_dataset

    write_dataset(tmp_path / "syn", n=40, seed=5, scale=0.25, progress=False)
    out = tmp_path / "landmarks.json"
    assert triangulate_cli.main(["--set", f"data.root={tmp_path / 'syn'}", "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    err_mm = 1000 * np.linalg.norm(read_landmarks(out).points - TANGO_LANDMARKS, axis=1)
    assert err_mm.max() < 5.0, err_mm
    assert summary["err_mm_vs_model_max"] == pytest.approx(err_mm.max())
