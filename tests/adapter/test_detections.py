"""bop_toolkit_adapter.formats.detections: reading, writing and grouping BOP detection files; errors name
the file, line and field."""

import json

import numpy as np
import pytest

from bop_toolkit_adapter.formats.detections import (
    Detection,
    detections_by_image,
    load_detections,
    parse_detections,
    top_k_per_object,
    write_detections,
)
from bop_toolkit_adapter.formats.rle import mask_bbox, rle_decode, rle_encode
from bop_toolkit_adapter.errors import BopInputError


def _write(tmp_path, entries, name="dets.json", indent=None):
    p = tmp_path / name
    p.write_text(json.dumps(entries, indent=indent))
    return p


def _entry(**kw):
    m = np.zeros((6, 8), bool)
    m[1:4, 2:5] = True
    d = {
        "scene_id": 1,
        "image_id": 2,
        "category_id": 3,
        "score": 0.5,
        "bbox": [2, 1, 3, 3],
        "segmentation": rle_encode(m),
        "time": 0.25,
    }
    d.update(kw)
    return d


def test_load_both_spellings_and_lazy_mask(tmp_path):
    m = np.zeros((6, 8), bool)
    m[1:4, 2:5] = True
    e2 = _entry(segmentation=rle_encode(m, compressed=True))
    e2.pop("image_id")
    e2.pop("category_id")
    e2.update(im_id=7, obj_id=9)
    e3 = _entry()
    e3.pop("segmentation")
    e3.pop("time")
    dets = load_detections(_write(tmp_path, [_entry(), e2, e3]))
    assert [(d.scene_id, d.im_id, d.obj_id) for d in dets] == [(1, 2, 3), (1, 7, 9), (1, 2, 3)]
    assert dets[0].bbox == (2.0, 1.0, 3.0, 3.0) and dets[0].time == 0.25
    assert "mask" not in dets[0].__dict__  # not decoded yet
    assert np.array_equal(dets[0].mask, m) and np.array_equal(dets[1].mask, m)
    assert dets[0].mask is dets[0].mask  # cached
    assert dets[2].mask is None and not dets[2].has_mask and dets[2].time == -1.0
    assert dets[1].image_size == (6, 8)


def test_write_and_from_mask_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    dets = []
    for i in range(5):
        m = np.zeros((20, 30), bool)
        y, x = rng.integers(0, 15), rng.integers(0, 25)
        m[y : y + 4, x : x + 3] = True
        dets.append(Detection.from_mask(1, i, 2, float(rng.random()), m, time=0.1, compressed=i % 2 == 1))
    assert dets[0].bbox[2:] == (3.0, 4.0)  # w = x_max - x_min + 1
    p = tmp_path / "out.json"
    write_detections(p, dets)
    back = load_detections(p)
    assert back == dets  # dataclass equality: ids, score, bbox, time
    for a, b in zip(dets, back):
        assert np.array_equal(a.mask, b.mask)
    assert mask_bbox(np.zeros((3, 3), bool)) is None


def test_grouping_and_top_k():
    def det(im, obj, score):
        return Detection(1, im, obj, score, (0.0, 0.0, 1.0, 1.0))

    dets = [det(1, 5, 0.2), det(1, 5, 0.9), det(1, 6, 0.4), det(2, 5, 0.3), det(1, 5, 0.9), det(1, 5, 0.5)]
    by = detections_by_image(dets)
    assert sorted(by) == [(1, 1), (1, 2)]
    assert [d.score for d in by[(1, 1)]] == [0.9, 0.9, 0.5, 0.4, 0.2]
    top = top_k_per_object(dets, k=2)
    assert [d.score for d in top[(1, 1, 5)]] == [0.9, 0.9]
    assert top[(1, 1, 5)][0] is dets[1] and top[(1, 1, 5)][1] is dets[4]  # ties keep file order
    assert [d.score for d in top[(1, 1, 6)]] == [0.4]
    assert len(top_k_per_object(dets, k=0)[(1, 1, 5)]) == 4
    assert (1, 1, 6) not in top_k_per_object(dets, k=1, min_score=0.45)


@pytest.mark.parametrize(
    "entry, message",
    [
        (lambda: {k: v for k, v in _entry().items() if k != "category_id"}, "missing field 'category_id' or 'obj_id'"),
        (lambda: {k: v for k, v in _entry().items() if k != "score"}, "missing field 'score'"),
        (lambda: _entry(bbox=[1, 2, 3]), "field 'bbox' must be"),
        (lambda: _entry(bbox=[1, 2, -3, 2]), "negative width"),
        (lambda: _entry(bbox=[6, 4, 5, 5]), "outside the 8 x 6 image"),
        (lambda: _entry(score="high"), "field 'score' must be a finite number"),
        (lambda: _entry(image_id=2.5), "field 'image_id' must be an integer"),
        (lambda: _entry(segmentation={"counts": [1, 2], "size": [6, 8]}), "sum to 3, not height x width"),
        (lambda: _entry(segmentation={"counts": [48], "size": [6]}), "segmentation.size"),
        (lambda: _entry(segmentation={"counts": [40, -2, 10], "size": [6, 8]}), "negative run length"),
        (lambda: _entry(segmentation={"counts": "1~", "size": [6, 8]}), "segmentation.counts"),
        (lambda: _entry(segmentation={"size": [6, 8]}), "field 'segmentation' must be"),
        (lambda: [1, 2], "expected an object"),
    ],
)
def test_broken_entries_name_file_line_and_field(tmp_path, entry, message):
    p = _write(tmp_path, [_entry(), _entry(), entry()], indent=1)
    with pytest.raises(BopInputError, match=message) as exc:
        load_detections(p)
    text = str(exc.value)
    assert "entry 2" in text and str(p) in text
    # the line is the one where the third entry starts in the pretty-printed file
    lines = p.read_text().splitlines()
    starts = [i + 1 for i, ln in enumerate(lines) if ln.startswith(" {") or ln.startswith(" [")]
    assert f"{p}:{starts[2]}: entry 2" in text


def test_broken_files(tmp_path):
    with pytest.raises(BopInputError, match="not found"):
        load_detections(tmp_path / "none.json")
    p = tmp_path / "bad.json"
    p.write_text('[\n{"scene_id": 1,\n "image_id": 2,,\n}]')
    with pytest.raises(BopInputError, match=r"bad.json:3: invalid JSON"):
        load_detections(p)
    p.write_text('{"scene_id": 1}')
    with pytest.raises(BopInputError, match="expected a JSON list"):
        load_detections(p)
    p.write_text('[{"scene_id": 1}] x')
    with pytest.raises(BopInputError, match="extra data"):
        load_detections(p)
    p.write_text("[]")
    assert load_detections(p) == []
    assert parse_detections(" [ ] ") == []


def test_bad_counts_type_found_when_decoding_directly():
    d = Detection(
        1, 1, 1, 0.5, (0.0, 0.0, 1.0, 1.0), segmentation={"counts": [1, 2], "size": [2, 2]}, source="x.json: entry 0"
    )
    with pytest.raises(BopInputError, match="x.json: entry 0: field 'segmentation'"):
        _ = d.mask


@pytest.mark.shared
def test_real_sam6d_file(shared_dir, lmo_dataset):
    dets = load_detections(shared_dir / "data" / "bop" / "detections" / "sam6d-ism_lmo-test_im3.json")
    assert len(dets) == 11
    assert all((d.scene_id, d.im_id, d.obj_id) == (2, 3, 5) for d in dets)
    top = top_k_per_object(dets, 1)[(2, 3, 5)][0]
    assert top.score == pytest.approx(0.7443360686302185)
    scene = lmo_dataset.scene(2)
    (gt_id,) = [g.gt_id for g in scene.gt[3] if g.obj_id == 5]
    visib = scene.mask_visib(3, gt_id)
    assert top.mask.shape == visib.shape == (480, 640)
    iou = (top.mask & visib).sum() / (top.mask | visib).sum()
    assert iou == pytest.approx(0.83, abs=0.01)
    # the other proposals are on other things
    others = [d for d in dets if d is not top]
    assert max((d.mask & visib).sum() / (d.mask | visib).sum() for d in others) < 0.1
    # the compressed encoding of a real mask round-trips
    assert np.array_equal(rle_decode(rle_encode(top.mask, compressed=True)), top.mask)


@pytest.mark.shared
def test_simulated_cnos_file(shared_dir, lmo_dataset):
    dets = load_detections(shared_dir / "data" / "bop" / "detections" / "sim-cnos_lmo-test.json")
    assert len(dets) == 836
    by = detections_by_image(dets)
    assert len(by) == 100 and all(k[0] == 2 for k in by)
    # one time per image
    assert all(len({d.time for d in lst}) == 1 for lst in by.values())
    scene = lmo_dataset.scene(2)
    # the best detection of object 6 in image 3 is its (eroded/dilated) visible mask
    top = top_k_per_object(by[(2, 3)], 1)[(2, 3, 6)][0]
    (gt_id,) = [g.gt_id for g in scene.gt[3] if g.obj_id == 6]
    visib = scene.mask_visib(3, gt_id)
    assert (top.mask & visib).sum() / (top.mask | visib).sum() > 0.6
    x, y, w, h = top.bbox
    assert (x, y, w, h) == tuple(float(v) for v in mask_bbox(top.mask))


def test_read_detections_file_drops_bad_entries_only(tmp_path):
    """Each refused entry is listed with its index, line, ids and the reason; the others are kept."""
    from bop_toolkit_adapter.formats.detections import read_detections_file

    entries = [
        _entry(),
        _entry(bbox=[6, 4, 5, 5]),
        _entry(bbox=[1, 2, -3, 2]),
        _entry(segmentation={"counts": [], "size": [6, 8]}),
        _entry(score=float("nan")),
        {k: v for k, v in _entry().items() if k != "scene_id"},
        _entry(score=0.1),
    ]
    p = _write(tmp_path, entries, indent=1)
    got = read_detections_file(p)
    assert [d.score for d in got] == [_entry()["score"], 0.1]
    assert [r["index"] for r in got.rejected] == [1, 2, 3, 4, 5]
    reasons = [r["reason"] for r in got.rejected]
    for needle, reason in zip(
        ["outside the 8 x 6 image", "negative width", "sum to 0", "finite number", "missing field 'scene_id'"], reasons
    ):
        assert needle in reason and f"{p}:" in reason
    assert got.rejected[0]["im_id"] == _entry()["image_id"] and got.rejected[4]["scene_id"] is None
    import hashlib

    assert got.sha256 == hashlib.sha256(p.read_bytes()).hexdigest()
    p.write_text("[{] ")
    with pytest.raises(BopInputError, match="invalid JSON"):  # a file that is not a list still fails
        read_detections_file(p)
