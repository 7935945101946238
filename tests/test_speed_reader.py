"""SPEED / SPEED+ readers on small hand-made folders, including every bad input."""

import json
import logging

import cv2
import numpy as np
import pytest

from jaxpose.data import detect_layout, open_split, read_labels
from jaxpose.errors import JaxposeInputError
from jaxpose.geometry import Camera

Q = [0.5, 0.5, -0.5, 0.5]


def entry(name, q=Q, t=(0.1, -0.2, 8.0), q_key="q_vbs2tango"):
    return {"filename": name, q_key: list(q), "r_Vo2To_vbs_true": list(t)}


def write_image(path, width, height, value=0):
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.full((height, width), value, np.uint8)
    img[: height // 2] = 200
    assert cv2.imwrite(str(path), img)


def make_speed(root, n=3, width=96, height=60, test_labels=True):
    cam = Camera.speed().scaled(width / 1920)
    (root / "camera.json").parent.mkdir(parents=True, exist_ok=True)
    (root / "camera.json").write_text(json.dumps(cam.to_json()))
    train = [entry(f"img{i:06d}.jpg", t=(0.0, 0.0, 5.0 + i)) for i in range(1, n + 1)]
    test = [{"filename": f"img{i:06d}.jpg"} for i in range(n + 1, n + 3)]
    (root / "train.json").write_text(json.dumps(train))
    (root / "test.json").write_text(json.dumps(test))
    if test_labels:
        (root / "test_labels.json").write_text(json.dumps([entry(e["filename"]) for e in test]))
    for e in train:
        write_image(root / "images" / "train" / e["filename"], width, height)
    for e in test:
        write_image(root / "images" / "test" / e["filename"], width, height)
    return root


def test_speed_split_reads_labels_and_images(tmp_path):
    root = make_speed(tmp_path / "speed")
    assert detect_layout(root) == "speed"
    ds = open_split(root, "train")
    assert len(ds) == 3 and ds.has_labels
    np.testing.assert_allclose(ds.t[:, 2], [6, 7, 8])
    np.testing.assert_allclose(ds.q[0], Q)
    s = ds[1]
    assert s.filename == "img000002.jpg" and s.image.shape == (60, 96) and s.image.dtype == np.uint8
    test = open_split(root, "test")
    assert not test.has_labels and test.q is None
    held = open_split(root, "test", labels_path=root / "test_labels.json")
    assert held.has_labels and held.filenames == test.filenames


@pytest.mark.parametrize("cache_images", [0, 2, 3])
def test_image_cache_keeps_decoded_images_up_to_its_budget(tmp_path, cache_images):
    """Cached images are the decoded ones, read-only, and read from memory afterwards (their
    files may go); the budget bounds how many are kept."""
    root = make_speed(tmp_path / "speed")
    plain = open_split(root, "train")
    for i in range(3):  # tell the images apart
        write_image(plain.image_path(i), 96, 60, value=40 * i)
    size_mb = plain.load_image(0).nbytes / 2**20
    ds = open_split(root, "train", cache_mb=cache_images * size_mb)
    first = [ds.load_image(i) for i in range(3)]
    for i in range(3):
        np.testing.assert_array_equal(first[i], plain.load_image(i))
        ds.image_path(i).unlink()
    for i in range(3):
        if i < cache_images:
            assert ds.load_image(i) is first[i] and not first[i].flags.writeable
        else:
            with pytest.raises(JaxposeInputError, match="file not found"):
                ds.load_image(i)
    for bad in (-1, float("inf"), float("nan")):
        with pytest.raises(JaxposeInputError, match="cache_mb"):
            open_split(root, "train", cache_mb=bad)


def test_scale_resizes_image_and_camera(tmp_path):
    root = make_speed(tmp_path / "speed")
    ds = open_split(root, "train", scale=0.5)
    assert ds.load_image(0).shape == (30, 48)
    assert (ds.camera.width, ds.camera.height) == (48, 30)
    np.testing.assert_allclose(ds.camera.K[0, 0], ds.native_camera.K[0, 0] / 2)


def test_speed_without_camera_json_uses_speed_camera(tmp_path):
    root = tmp_path / "s"
    root.mkdir()
    (root / "train.json").write_text(json.dumps([entry("a.jpg")]))
    ds = open_split(root, "train")
    np.testing.assert_allclose(ds.camera.K, Camera.speed().K)
    with pytest.raises(JaxposeInputError, match=r"a.jpg: file not found \(entry 0"):
        ds.load_image(0)


def test_speedplus_layout(tmp_path):
    root = tmp_path / "speedplus"
    (root / "synthetic").mkdir(parents=True)
    cam = Camera(K=np.array([[150.0, 0, 47.5], [0, 150.0, 29.5], [0, 0, 1]]), dist=np.array([-0.2, 0.1, 0, 0, 0]), width=96, height=60)
    (root / "camera.json").write_text(json.dumps(cam.to_json()))
    (root / "synthetic" / "train.json").write_text(json.dumps([entry("img000001.jpg", q_key="q_vbs2tango_true")]))
    (root / "synthetic" / "validation.json").write_text(json.dumps([entry("img000002.jpg", q_key="q_vbs2tango_true")]))
    (root / "lightbox").mkdir()
    (root / "lightbox" / "test.json").write_text(json.dumps([{"filename": "img000001.jpg"}]))
    write_image(root / "synthetic" / "images" / "img000001.jpg", 96, 60)
    write_image(root / "lightbox" / "images" / "img000001.jpg", 96, 60)
    assert detect_layout(root) == "speedplus"
    tr = open_split(root, "synthetic/train")
    np.testing.assert_allclose(tr.q[0], Q)
    np.testing.assert_allclose(tr.camera.dist, cam.dist)
    assert tr.load_image(0).shape == (60, 96)
    assert open_split(root, "synthetic/validation").filenames == ("img000002.jpg",)
    lb = open_split(root, "lightbox")
    assert not lb.has_labels and lb.load_image(0).shape == (60, 96)
    with pytest.raises(JaxposeInputError, match="unknown SPEED\\+ split 'train'"):
        open_split(root, "train")


@pytest.mark.parametrize(
    "bad, message",
    [
        ({"filename": "b.jpg", "r_Vo2To_vbs_true": [0, 0, 5]}, r"entry 1 \(b.jpg\): missing key 'q_vbs2tango'"),
        ({"filename": "b.jpg", "q_vbs2tango": Q}, r"entry 1 \(b.jpg\): missing key 'r_Vo2To_vbs_true'"),
        ({"q_vbs2tango": Q, "r_Vo2To_vbs_true": [0, 0, 5]}, r"entry 1: missing key 'filename'"),
        (entry("b.jpg", q=[1, 1, 0, 0]), r"entry 1 \(b.jpg\): 'q_vbs2tango' is not a unit quaternion"),
        (entry("b.jpg", q=[np.nan, 0, 0, 1]), r"entry 1 \(b.jpg\): 'q_vbs2tango' must be 4 finite"),
        (entry("b.jpg", q=[1, 0, 0]), r"must be 4 finite numbers"),
        (entry("b.jpg", t=[0, 0, -3]), r"entry 1 \(b.jpg\): 'r_Vo2To_vbs_true' has non-positive depth"),
        (entry("b.jpg", t=[0, 0, 0]), r"non-positive depth"),
        (entry("b.jpg", t=["a", 0, 1]), r"must be lists of numbers"),
    ],
)
def test_bad_label_entries_are_named(tmp_path, bad, message, caplog):
    path = tmp_path / "train.json"
    text = json.dumps([entry("a.jpg"), bad]).replace("NaN", "NaN")
    path.write_text(text)
    with pytest.raises(JaxposeInputError, match=message) as e:
        read_labels(path, labelled=True)
    assert str(path) in str(e.value)
    with caplog.at_level(logging.WARNING):
        labels = read_labels(path, labelled=True, skip_bad=True)
    assert labels.filenames == ("a.jpg",) and len(labels.skipped) == 1
    assert "entry 1" in caplog.text


@pytest.mark.parametrize("content, message", [("[{", "malformed JSON"), ('{"a": 1}', "expected a JSON list")])
def test_malformed_label_file(tmp_path, content, message):
    (tmp_path / "train.json").write_text(content)
    with pytest.raises(JaxposeInputError, match=message):
        read_labels(tmp_path / "train.json", labelled=True)


def test_duplicate_filenames(tmp_path):
    (tmp_path / "train.json").write_text(json.dumps([entry("a.jpg"), entry("a.jpg")]))
    with pytest.raises(JaxposeInputError, match="'a.jpg' appears more than once"):
        read_labels(tmp_path / "train.json", labelled=True)


def test_missing_and_corrupt_images(tmp_path, caplog):
    root = make_speed(tmp_path / "speed", n=3)
    (root / "images" / "train" / "img000002.jpg").write_bytes(b"not a jpeg")
    (root / "images" / "train" / "img000003.jpg").unlink()
    ds = open_split(root, "train")
    with pytest.raises(JaxposeInputError, match=r"img000002.jpg: not a readable image \(entry 1"):
        ds.load_image(1)
    with pytest.raises(JaxposeInputError, match=r"img000003.jpg: file not found"):
        ds.load_image(2)
    with caplog.at_level(logging.WARNING):
        got = [i for i, _ in ds.iter_images(skip_bad=True)]
    assert got == [0] and "img000002.jpg" in caplog.text and "img000003.jpg" in caplog.text
    with pytest.raises(JaxposeInputError):
        list(ds.iter_images())


def test_image_size_must_match_camera(tmp_path):
    root = make_speed(tmp_path / "speed", n=1)
    write_image(root / "images" / "train" / "img000001.jpg", 50, 40)
    with pytest.raises(JaxposeInputError, match=r"img000001.jpg: image is 50x40 but the camera .* is 96x60"):
        open_split(root, "train").load_image(0)


def test_missing_folder_and_unknown_layout(tmp_path):
    with pytest.raises(JaxposeInputError, match="does not exist"):
        open_split(tmp_path / "nope", "train")
    with pytest.raises(JaxposeInputError, match="neither a SPEED folder"):
        open_split(tmp_path, "train")


def test_held_out_labels_must_cover_split(tmp_path):
    root = make_speed(tmp_path / "speed")
    (root / "test_labels.json").write_text(json.dumps([entry("img000004.jpg")]))
    with pytest.raises(JaxposeInputError, match="no labels for 1 image"):
        open_split(root, "test", labels_path=root / "test_labels.json")


@pytest.mark.parametrize(
    "content, message",
    [
        ("{", "malformed JSON"),
        ('{"Nu": 10, "Nv": 10}', "missing key 'cameraMatrix'"),
        ('{"Nu": 10, "Nv": 10, "cameraMatrix": [[1, 0], [0, 1]]}', "must be 3x3"),
        ('{"Nu": 10, "Nv": 10, "cameraMatrix": [[NaN, 0, 5], [0, 1, 5], [0, 0, 1]]}', "not finite"),
    ],
)
def test_bad_camera_json(tmp_path, content, message):
    (tmp_path / "camera.json").write_text(content)
    with pytest.raises(JaxposeInputError, match=message):
        Camera.from_json(tmp_path / "camera.json")
