"""The synthetic SPEED-format generator: layout, determinism, label/render agreement, resume."""

import json

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpose.data import in_frame
from jaxpose.data.synthetic import (
    SUPERSAMPLE,
    Scene,
    SyntheticGenerator,
    closeup_indices,
    render_satellite,
    select_annotation_images,
    simulate_clicks,
    write_dataset,
)
from jaxpose.data.tango import (
    ANTENNA_TIPS,
    BODY_CORNERS,
    LANDMARK_NAMES,
    MATERIAL_BODY,
    PANEL_CORNERS,
    TANGO_LANDMARKS,
    TANGO_MESH,
    Mesh,
)
from jaxpose.errors import JaxposeInputError
from jaxpose.geometry import Camera, project, quat_to_rotmat

ARGS = dict(n=16, seed=3, scale=0.2, test_fraction=0.25, progress=False)
N_TRAIN, N_TEST = 12, 4
LABEL_KEYS = {"filename", "q_vbs2tango", "r_Vo2To_vbs_true"}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synthetic")
    summary = write_dataset(out, **ARGS)
    return out, summary


def read_json(path):
    return json.loads(path.read_text())


def load_images(out, split):
    return {p.name: cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted((out / "images" / split).glob("*.jpg"))}


def labelled_images(out):
    """(split, index, label, image) of every image, train then test."""
    labels = {"train": read_json(out / "train.json"), "test": read_json(out / "test_labels.json")}
    for split, entries in labels.items():
        for i, e in enumerate(entries):
            img = cv2.imread(str(out / "images" / split / e["filename"]), cv2.IMREAD_GRAYSCALE)
            yield split, i, e, img


def project_label(entry, points, camera):
    q, t = jnp.asarray(entry["q_vbs2tango"]), jnp.asarray(entry["r_Vo2To_vbs_true"])
    return np.asarray(project(q, t, jnp.asarray(points), camera))


def test_speed_layout_and_keys(dataset):
    out, summary = dataset
    assert (summary["n_train"], summary["n_test"], summary["n_rendered"]) == (N_TRAIN, N_TEST, N_TRAIN + N_TEST)
    train, test, test_labels = (read_json(out / f) for f in ("train.json", "test.json", "test_labels.json"))
    assert len(train) == N_TRAIN and len(test) == N_TEST
    assert all(set(e) == LABEL_KEYS for e in train + test_labels)
    assert all(set(e) == {"filename"} for e in test)
    assert [e["filename"] for e in test] == [e["filename"] for e in test_labels]
    names = [e["filename"] for e in train + test]
    assert names == [f"img{i:06d}.jpg" for i in range(1, N_TRAIN + N_TEST + 1)]
    assert sorted(load_images(out, "train")) == [e["filename"] for e in train]
    assert sorted(load_images(out, "test")) == [e["filename"] for e in test]
    for e in train + test_labels:
        assert np.linalg.norm(e["q_vbs2tango"]) == pytest.approx(1.0, abs=1e-12)
        assert len(e["r_Vo2To_vbs_true"]) == 3 and e["r_Vo2To_vbs_true"][2] > 0
    meta = read_json(out / "synthetic_meta.json")
    assert (meta["seed"], meta["scale"], meta["n"]) == (ARGS["seed"], ARGS["scale"], ARGS["n"])
    np.testing.assert_array_equal(meta["landmarks_m"], TANGO_LANDMARKS)


def test_camera_json_is_the_scaled_speed_camera(dataset):
    out, _ = dataset
    cam, ref = Camera.from_json(out / "camera.json"), Camera.speed().scaled(ARGS["scale"])
    assert (cam.width, cam.height) == (ref.width, ref.height) == (384, 240)
    np.testing.assert_allclose(cam.K, ref.K, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(cam.dist, ref.dist)
    raw = read_json(out / "camera.json")
    assert raw["fx"] == pytest.approx(0.0176) and raw["ppx"] == pytest.approx(5.86e-6 / ARGS["scale"])
    for img in load_images(out, "train").values():
        assert img.shape == (ref.height, ref.width)


def test_deterministic_for_a_seed(dataset, tmp_path):
    out, _ = dataset
    again = tmp_path / "again"
    write_dataset(again, **ARGS, workers=2)  # rendered in two processes: the same bytes
    assert (again / "train.json").read_bytes() == (out / "train.json").read_bytes()
    assert (again / "landmarks_2d.json").read_bytes() == (out / "landmarks_2d.json").read_bytes()
    for split in ("train", "test"):
        a, b = load_images(out, split), load_images(again, split)
        assert a.keys() == b.keys()
        assert all(np.array_equal(a[k], b[k]) for k in a)
    other = tmp_path / "other"
    write_dataset(other, **{**ARGS, "seed": ARGS["seed"] + 1})
    assert (other / "train.json").read_bytes() != (out / "train.json").read_bytes()
    a, b = load_images(out, "train"), load_images(other, "train")
    assert not any(np.array_equal(a[k], b[k]) for k in a)


def test_half_space_half_earth(dataset):
    out, _ = dataset
    gen = SyntheticGenerator(ARGS["seed"], ARGS["scale"], N_TRAIN)
    kinds = [gen.scene(split, i).earth is None for split, i, _, _ in labelled_images(out)]
    assert 4 <= sum(kinds) <= 12
    for (split, i, _, img), space in zip(labelled_images(out), kinds):
        if not space:  # the Earth (or its limb) fills part of the frame
            assert np.mean(img > 8) > 0.08


def test_rendered_satellite_is_where_the_labels_project(dataset):
    """In space images: a body corner has satellite pixels around it (the corner pixel itself
    is on an edge, so the max over its 3x3 neighbourhood), and away from the projected mesh
    (its convex hull grown by 3 px) there is only sensor noise."""
    out, _ = dataset
    camera = Camera.from_json(out / "camera.json")
    gen = SyntheticGenerator(ARGS["seed"], ARGS["scale"], N_TRAIN)
    checked_corners = checked_images = 0
    for split, i, entry, img in labelled_images(out):
        if gen.scene(split, i).earth is not None:
            continue
        uv = project_label(entry, TANGO_LANDMARKS[list(BODY_CORNERS)], camera)
        for u, v in uv[in_frame(uv, camera.width, camera.height)]:
            iu, iv = int(round(u)), int(round(v))
            patch = img[max(iv - 1, 0) : iv + 2, max(iu - 1, 0) : iu + 2]
            # The darkest face (solar cells, shadowed, lowest exposure) is ~16 DN.
            assert patch.max() >= 12, (entry["filename"], u, v)
            checked_corners += 1
        hull = cv2.convexHull(np.round(project_label(entry, TANGO_MESH.vertices, camera)).astype(np.int32))
        mask = np.zeros(img.shape, np.uint8)
        cv2.fillConvexPoly(mask, hull, 1)
        far = img[cv2.dilate(mask, np.ones((7, 7), np.uint8)) == 0].astype(float)
        assert far.mean() < 2.0 and np.quantile(far, 0.999) <= 12 and far.max() <= 25, entry["filename"]
        checked_images += 1
    assert checked_images >= 4 and checked_corners >= 12


def test_supersampled_fill_is_unbiased():
    """A single quad: its rendered coverage has the exact projected area and centroid, to
    the rasteriser's 1 / (2 SUPERSAMPLE) px per edge -- the half-pixel convention holds."""
    quad = np.array([[-0.3, -0.2, 0.0], [0.35, -0.25, 0.0], [0.3, 0.3, 0.0], [-0.25, 0.2, 0.0]])
    mesh = Mesh(
        vertices=quad,
        faces=((0, 1, 2, 3),),
        normals=np.array([[0.0, 0.0, -1.0]]),
        materials=np.array([MATERIAL_BODY]),
        parts=np.array([0]),
        separators=np.zeros((1, 1, 4)),
    )
    camera = Camera.speed().scaled(0.1)
    rng = np.random.default_rng(0)
    for _ in range(5):
        t = np.array([*rng.uniform(-0.5, 0.5, 2), rng.uniform(8.0, 12.0)])
        scene = Scene(
            q=np.array([1.0, 0, 0, 0]), t=t, sun=np.array([0.0, 0, -1]), exposure=1.0,
            earth=None, blur_sigma=0.0, read_noise=0.0, noise_seed=0,
        )  # fmt: skip
        _, coverage, x0, y0 = render_satellite(scene, camera, mesh)
        uv = project_label({"q_vbs2tango": scene.q, "r_Vo2To_vbs_true": t}, quad, camera)
        x, y = uv[:, 0], uv[:, 1]
        xn, yn = np.roll(x, -1), np.roll(y, -1)
        cross = x * yn - xn * y
        area = cross.sum() / 2
        centroid = np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6 * area)
        perimeter = np.linalg.norm(uv - np.roll(uv, -1, axis=0), axis=1).sum()
        ys, xs = np.mgrid[: coverage.shape[0], : coverage.shape[1]]
        got = np.array([(coverage * (xs + x0)).sum(), (coverage * (ys + y0)).sum()]) / coverage.sum()
        assert coverage.sum() - area == pytest.approx(perimeter / (2 * SUPERSAMPLE), abs=0.05 * perimeter)
        np.testing.assert_allclose(got, centroid, atol=0.05)


def test_resume_restores_deleted_images(dataset, tmp_path):
    out = tmp_path / "resume"
    write_dataset(out, **ARGS)
    reference = load_images(dataset[0], "train")
    deleted = ["img000002.jpg", "img000007.jpg"]
    for name in deleted:
        (out / "images" / "train" / name).unlink()
    (out / "train.json").unlink()
    summary = write_dataset(out, **ARGS)
    assert summary["n_rendered"] == len(deleted)
    back = load_images(out, "train")
    assert all(np.array_equal(back[name], reference[name]) for name in deleted)
    assert (out / "train.json").read_bytes() == (dataset[0] / "train.json").read_bytes()


@pytest.mark.parametrize(
    "change, key",
    [({"seed": 4}, "seed"), ({"scale": 0.25}, "scale"), ({"n": 17}, "n"), ({"test_fraction": 0.3}, "test_fraction")],
)
def test_mismatched_arguments_are_refused(dataset, change, key):
    out, _ = dataset
    with pytest.raises(JaxposeInputError, match=rf"made with {key}="):
        write_dataset(out, **{**ARGS, **change})


@pytest.mark.parametrize("bad, match", [({"scale": 0.0}, "scale"), ({"seed": -1}, "seed"), ({"workers": -1}, "workers")])
def test_bad_arguments_are_named(tmp_path, bad, match):
    with pytest.raises(JaxposeInputError, match=match):
        write_dataset(tmp_path, **{**ARGS, **bad})
    assert not any(tmp_path.iterdir())  # refused before anything is written


def test_images_without_meta_are_refused(tmp_path):
    (tmp_path / "images" / "train").mkdir(parents=True)
    (tmp_path / "images" / "train" / "img000001.jpg").write_bytes(b"")
    with pytest.raises(JaxposeInputError, match="no synthetic_meta.json"):
        write_dataset(tmp_path, **ARGS)


def test_landmark_annotations(dataset):
    out, _ = dataset
    camera = Camera.from_json(out / "camera.json")
    ann = read_json(out / "landmarks_2d.json")
    assert ann["landmark_names"] == list(LANDMARK_NAMES)
    assert ann["image_size"] == [camera.width, camera.height]
    assert len(ann["annotations"]) == 9
    train = {e["filename"]: e for e in read_json(out / "train.json")}
    errors = []
    for a in ann["annotations"]:
        entry = train[a["filename"]]
        uv = project_label(entry, TANGO_LANDMARKS, camera)
        visible = in_frame(uv, camera.width, camera.height)
        assert [p is None for p in a["points"]] == list(~visible)
        errors += [np.linalg.norm(np.subtract(p, z)) for p, z in zip(a["points"], uv) if p is not None]
        assert np.linalg.norm(entry["r_Vo2To_vbs_true"]) < 8.0  # close-ups
    # 2D Gaussian clicks, sigma 1 full-resolution px = `scale` px here: RMS radius sqrt(2) sigma,
    # P(r > 5 sigma) = exp(-12.5) per click.
    sigma = ARGS["scale"]
    assert max(errors) < 5.0 * sigma and 1.0 * sigma < np.sqrt(np.mean(np.square(errors))) < 2.0 * sigma


def test_annotation_views_are_diverse(dataset):
    out, _ = dataset
    train = {e["filename"]: e for e in read_json(out / "train.json")}
    chosen = [train[a["filename"]] for a in read_json(out / "landmarks_2d.json")["annotations"]]
    dirs = []
    for e in chosen:  # direction from the satellite to the camera, body frame
        R = np.asarray(quat_to_rotmat(jnp.asarray(e["q_vbs2tango"])))
        t = np.asarray(e["r_Vo2To_vbs_true"])
        dirs.append(-R.T @ t / np.linalg.norm(t))
    dirs = np.array(dirs)
    cos = dirs @ dirs.T
    np.fill_diagonal(cos, -1.0)
    # 9 greedily spread directions on the sphere: neighbours are tens of degrees apart.
    assert np.degrees(np.arccos(cos.max())) > 30.0


def test_simulated_clicks_are_null_exactly_off_the_image():
    uv = np.array([[-0.6, 10.0], [-0.4, 10.0], [99.4, 5.0], [99.6, 5.0], [50.0, 59.6], [50.0, -3.0]])
    clicks = simulate_clicks(uv, 100, 60, 1.0, np.random.default_rng(0))
    assert [c is None for c in clicks] == [True, False, False, True, True, True]
    for c in clicks:
        if c is not None:
            assert -0.5 <= c[0] < 99.5 and -0.5 <= c[1] < 59.5


def test_annotation_selection_prefers_close_full_views():
    camera = Camera.speed().scaled(0.2)
    gen = SyntheticGenerator(0, 0.2, 60)
    labels = [
        {"q_vbs2tango": s.q.tolist(), "r_Vo2To_vbs_true": s.t.tolist()} for s in (gen.scene("train", i) for i in range(60))
    ]
    chosen = select_annotation_images(labels, camera)
    assert len(chosen) == 9
    for i in chosen:
        uv = project_label(labels[i], TANGO_LANDMARKS, camera)
        assert np.all(in_frame(uv, camera.width, camera.height))
    # The generator plants 9 close-ups at 4.5-6 m; nothing much farther is chosen.
    assert max(np.linalg.norm(labels[i]["r_Vo2To_vbs_true"]) for i in chosen) < 7.5
    assert len(set(closeup_indices(60))) == 9


def test_mesh_is_built_on_the_landmarks():
    verts = TANGO_MESH.vertices
    for i in PANEL_CORNERS + BODY_CORNERS:
        assert np.min(np.linalg.norm(verts - TANGO_LANDMARKS[i], axis=1)) == 0.0
    # Each antenna tip is the centre of its rod's end cap.
    for i in ANTENNA_TIPS:
        cap = [f for f in TANGO_MESH.faces if np.allclose(verts[list(f)].mean(axis=0), TANGO_LANDMARKS[i])]
        assert len(cap) == 1


def part_vertices(mesh, part):
    return mesh.vertices[np.unique([v for f, p in zip(mesh.faces, mesh.parts) if p == part for v in f])]


def test_mesh_normals_point_out_of_their_convex_part():
    mesh = TANGO_MESH
    for f, n, part in zip(mesh.faces, mesh.normals, mesh.parts):
        centre = part_vertices(mesh, part).mean(axis=0)
        assert n @ (mesh.vertices[list(f)].mean(axis=0) - centre) > 0


def test_part_order_respects_every_separating_plane():
    mesh = TANGO_MESH
    for i in range(mesh.n_parts):
        for j in range(mesh.n_parts):
            if i != j:
                n, d = mesh.separators[i, j, :3], mesh.separators[i, j, 3]
                assert np.all(part_vertices(mesh, i) @ n >= d - 1e-9)
                assert np.all(part_vertices(mesh, j) @ n <= d + 1e-9)
    rng = np.random.default_rng(0)
    for _ in range(500):
        c = rng.standard_normal(3)
        c *= rng.uniform(2.0, 60.0) / np.linalg.norm(c)
        order = mesh.part_order(c)
        # A part drawn later is never one the camera sees behind an earlier one.
        for a in range(mesh.n_parts):
            for b in range(a + 1, mesh.n_parts):
                n, d = mesh.separators[order[a], order[b], :3], mesh.separators[order[a], order[b], 3]
                assert n @ c <= d


def test_read_back_by_the_speed_reader(dataset):
    from jaxpose.data import open_split

    out, _ = dataset
    gen = SyntheticGenerator(ARGS["seed"], ARGS["scale"], N_TRAIN)
    train = open_split(out, "train")
    held = open_split(out, "test", labels_path=out / "test_labels.json")
    assert not open_split(out, "test").has_labels
    for split, ds in (("train", train), ("test", held)):
        for i in range(len(ds)):
            scene = gen.scene(split, i)
            np.testing.assert_allclose(ds.q[i], scene.q, rtol=0, atol=1e-15)
            np.testing.assert_array_equal(ds.t[i], scene.t)
            np.testing.assert_array_equal(ds.load_image(i), load_images(out, split)[ds.filenames[i]])
    np.testing.assert_allclose(train.camera.K, gen.camera.K, atol=1e-12)
