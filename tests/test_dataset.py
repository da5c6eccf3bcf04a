"""common.dataset: label writing, atomic files, and loading both the keyservo and the KPDataGenerator layouts."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from common.dataset import (
    DatasetError,
    atomic_write_bytes,
    frame_id,
    load_dataset,
    remove_stale_temps,
    variants,
    write_image,
    write_label,
)


def _png(path, value: int, size: int = 24) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.full((size, size, 3), value, np.uint8))


def _paper_label(image_rgb: str, kps, *, id_=0) -> dict:
    """A label as KPDataGenerator writes it: integer id, [[x, y, v]] per keypoint, square boxes."""
    return {"id": id_, "image_rgb": image_rgb,
            "bboxes": [[x - 10, y - 10, x + 10, y + 10] for x, y, _ in kps],
            "keypoints": [[[x, y, v]] for x, y, v in kps]}


def _keyservo_dataset(root, n: int = 2, k: int = 3) -> None:
    (root / "labels").mkdir(parents=True)
    (root / "meta.json").write_text(json.dumps({"profile": "planar3", "frames": n}))
    for i in range(n):
        fid = frame_id(i)
        for variant, value in (("images", 10), ("clean", 20)):
            _png(root / variant / f"{fid}.png", value + i)
        xy = np.arange(2 * k, dtype=float).reshape(k, 2) + i
        write_label(root / "labels" / f"{fid}.json", frame_id=fid, image_rgb=f"images/{fid}.png", keypoints=xy,
                    visible=np.array([True] * (k - 1) + [False]), bboxes=np.hstack([xy - 10, xy + 10]),
                    truth=xy + 0.25, q=np.array([0.1, 0.2]), extra={"phase": 1})


def test_frame_id_and_label_format(tmp_path):
    assert frame_id(42) == "000042"
    with pytest.raises(DatasetError):
        frame_id(10**6)
    path = tmp_path / "a.json"
    write_label(path, frame_id="000007", image_rgb="images/000007.png", keypoints=np.array([[1.5, 2.25], [9, 9]]),
                visible=np.array([True, False]), bboxes=np.array([[0, 0, 3, 4], [5, 5, 6, 6]]),
                truth=np.array([[1.4, 2.2], [8, 8]]), q=np.array([0.5]))
    data = json.loads(path.read_text())
    assert data["keypoints"] == [[[1.5, 2.25, 1]], [[0.0, 0.0, 0]]]       # paper nesting, v=0 zeroed
    assert data["bboxes"] == [[0, 0, 3, 4], [0, 0, 0, 0]]
    assert data["id"] == "000007" and data["truth"][1] == [8, 8] and data["q"] == [0.5]
    with pytest.raises(DatasetError, match="overwrite"):
        write_label(path, frame_id="1", image_rgb="x.png", keypoints=np.zeros((1, 2)), visible=np.ones(1, bool),
                    bboxes=np.zeros((1, 4)), extra={"keypoints": 1})
    with pytest.raises(DatasetError, match=r"\(K, 2\)"):
        write_label(path, frame_id="1", image_rgb="x.png", keypoints=np.zeros((2, 2)), visible=np.ones(1, bool),
                    bboxes=np.zeros((1, 4)))


def test_atomic_writes_leave_no_partial_files(tmp_path):
    target = tmp_path / "f.bin"
    atomic_write_bytes(target, b"old")

    with pytest.raises(TypeError):
        atomic_write_bytes(target, object())  # type: ignore[arg-type]
    assert target.read_bytes() == b"old" and not list(tmp_path.glob(".*.tmp"))
    (tmp_path / ".g.png.123.tmp").write_bytes(b"x")
    assert remove_stale_temps(tmp_path) == 1 and remove_stale_temps(tmp_path / "none") == 0
    write_image(tmp_path / "m.png", np.arange(16, dtype=np.uint8).reshape(4, 4))
    assert cv2.imread(str(tmp_path / "m.png"), cv2.IMREAD_UNCHANGED).tolist() == \
        np.arange(16).reshape(4, 4).tolist()


def test_keyservo_layout_and_variants(tmp_path):
    root = tmp_path / "ds"
    _keyservo_dataset(root)
    ds = load_dataset(root)
    assert ds.layout == "keyservo" and len(ds) == 2 and ds.n_keypoints == 3 and ds.meta["profile"] == "planar3"
    s = ds[1]
    assert s.image_path == root / "images" / "000001.png" and s.id == "000001"
    assert s.visible.tolist() == [True, True, False] and s.keypoints[0].tolist() == [1.0, 2.0]
    np.testing.assert_allclose(s.truth[:2], s.keypoints[:2] + 0.25)
    assert s.bboxes.shape == (3, 4) and s.q.tolist() == [0.1, 0.2]
    assert s.load_image()[0, 0].tolist() == [11, 11, 11]
    assert load_dataset(root, variant="clean")[1].load_image()[0, 0].tolist() == [21, 21, 21]
    assert variants(root) == ["clean", "images"]
    with pytest.raises(DatasetError, match="has clean, images"):
        load_dataset(root, variant="removed_net")
    (root / "clean" / "000000.png").unlink()
    with pytest.raises(DatasetError, match="000000.json.*missing"):
        load_dataset(root, variant="clean")


def test_paper_kpdatagenerator_layout(tmp_path):
    """The paper's public format: relative to the JSON, relative to the root, absolute, and a foreign absolute path."""
    root = tmp_path / "kprcnn_dataset"
    _png(root / "000000.rgb.jpg", 50)                                  # next to its JSON (KPDataGenerator)
    _png(root / "images" / "000001.png", 60)                           # relative to the dataset root
    _png(tmp_path / "elsewhere" / "000002.png", 70)                    # absolute
    _png(root / "000003.png", 80)                                      # absolute path from another machine
    kps = [(10.5, 12.0, 1), (20.0, 5.0, 1), (3.0, 4.0, 0)]
    (root / "000000.json").write_text(json.dumps(_paper_label("000000.rgb.jpg", kps, id_=0)))
    (root / "000001.json").write_text(json.dumps(_paper_label("images/000001.png", kps, id_=1)))
    (root / "000002.json").write_text(json.dumps(_paper_label(str(tmp_path / "elsewhere" / "000002.png"), kps,
                                                              id_=2)))
    (root / "000003.json").write_text(json.dumps(_paper_label("/home/someone/data/000003.png", kps, id_=3)))
    ds = load_dataset(root)
    assert ds.layout == "kpdatagenerator" and len(ds) == 4 and ds.n_keypoints == 3 and ds.meta is None
    assert [s.load_image()[0, 0, 0] for s in ds] == [50, 60, 70, 80]
    s = ds[0]
    assert s.id == "0" and s.truth is None and s.q is None
    assert s.keypoints.tolist() == [[10.5, 12.0], [20.0, 5.0], [3.0, 4.0]]
    assert s.visible.tolist() == [True, True, False]
    assert s.bboxes[0].tolist() == [0.5, 2.0, 20.5, 22.0]
    with pytest.raises(DatasetError, match="KPDataGenerator"):
        load_dataset(root, variant="clean")


def test_paper_layout_json_in_a_subfolder(tmp_path):
    root = tmp_path / "ds"
    _png(root / "images" / "a.png", 5)
    (root / "json").mkdir()
    (root / "json" / "a.json").write_text(json.dumps(_paper_label("images/a.png", [(1, 2, 1)])))
    ds = load_dataset(root)
    assert len(ds) == 1 and ds[0].image_path == root / "images" / "a.png"


@pytest.mark.parametrize("name, content, words", [
    ("bad.json", "{not json", "bad.json: malformed JSON"),
    ("list.json", "[1, 2]", "list.json: a label file must hold a JSON object"),
    ("nokp.json", json.dumps({"image_rgb": "a.png", "keypoints": []}), "nokp.json: 'keypoints'"),
    ("boxes.json", json.dumps({"image_rgb": "a.png", "keypoints": [[[1, 2, 1]], [[1, 2, 1]], [[1, 2, 1]]],
                               "bboxes": [[0, 0, 1, 1]]}), "boxes.json: 'bboxes'"),
    ("nan.json", '{"image_rgb": "a.png", "keypoints": [[[NaN, 2, 1]], [[1, 2, 1]], [[1, 2, 1]]]}',
     "nan.json: keypoint 0"),
    ("noimg.json", json.dumps(_paper_label("missing.png", [(1, 2, 1)] * 3)), "noimg.json: image 'missing.png'"),
    ("k2.json", json.dumps(_paper_label("a.png", [(1, 2, 1)] * 2)), "k2.json: 2 keypoints, but"),
])
def test_bad_files_raise_dataset_error_naming_the_file(tmp_path, name, content, words):
    root = tmp_path / "ds"
    _png(root / "a.png", 1)
    (root / "a.json").write_text(json.dumps(_paper_label("a.png", [(1, 2, 1)] * 3)))
    (root / name).write_text(content)
    with pytest.raises(DatasetError, match=words.replace("(", r"\(").replace("[", r"\[")):
        load_dataset(root)


def test_empty_or_missing_folder(tmp_path):
    with pytest.raises(DatasetError, match="no such dataset folder"):
        load_dataset(tmp_path / "nope")
    with pytest.raises(DatasetError, match="no label files"):
        load_dataset(tmp_path)
    with pytest.raises(DatasetError, match="layout"):
        load_dataset(tmp_path, layout="coco")
