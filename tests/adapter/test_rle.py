"""bop_toolkit_adapter.formats.rle: COCO run-length encoding round trips, known strings, malformed input."""

import numpy as np
import pytest

from bop_toolkit_adapter.formats.rle import rle_counts, rle_decode, rle_encode, rle_from_string, rle_to_string


def _random_masks(seed=0, n=60):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        h, w = rng.integers(1, 40, 2)
        kind = i % 4
        if kind == 0:  # salt and pepper: many short runs
            m = rng.random((h, w)) < rng.random()
        elif kind == 1:  # one blob (long runs, large deltas)
            yy, xx = np.mgrid[:h, :w]
            m = (yy - rng.uniform(0, h)) ** 2 + (xx - rng.uniform(0, w)) ** 2 < rng.uniform(1, 400)
        elif kind == 2:
            m = np.ones((h, w), bool)
        else:
            m = np.zeros((h, w), bool)
        out.append(m)
    out.append(np.zeros((480, 640), bool))
    big = np.zeros((480, 640), bool)
    big[300:, 639] = True  # a run of > 2^15 zeros first, then short ones: multi-chunk values
    big[0, 0] = True
    out.append(big)
    return out


@pytest.mark.parametrize("compressed", [False, True])
def test_round_trip_random_masks(compressed):
    for m in _random_masks():
        seg = rle_encode(m, compressed=compressed)
        assert seg["size"] == [m.shape[0], m.shape[1]]
        assert isinstance(seg["counts"], str if compressed else list)
        back = rle_decode(seg)
        assert back.dtype == bool and back.shape == m.shape
        assert np.array_equal(back, m)
        # both encodings hold the same run lengths
        assert np.array_equal(rle_from_string(rle_encode(m, True)["counts"]), rle_counts(m))


def test_hand_made_uncompressed_case():
    # 3 x 2 image, column-major: column 0 = pixels (0,0),(1,0),(2,0), then column 1.
    # counts [1, 3, 2] -> 1 background, 3 foreground, 2 background
    m = rle_decode({"counts": [1, 3, 2], "size": [3, 2]})
    assert m.tolist() == [[False, True], [True, False], [True, False]]
    # first run is background: a mask whose first pixel is set starts with a 0 count
    assert rle_counts(np.array([[True, False], [False, False]])).tolist() == [0, 1, 3]
    assert rle_encode(np.array([[True, True]]))["counts"] == [0, 2]


def test_hand_made_compressed_case():
    # values < 16 are one character 48 + v; the 4th count on is coded as a difference to counts[i - 2]
    assert rle_to_string([1, 3, 2]) == "132"
    assert rle_to_string([5, 2, 5, 2, 5]) == "525" + chr(48 + 0) + chr(48 + 0)
    assert rle_from_string("52500").tolist() == [5, 2, 5, 2, 5]
    # 100 = 0b11_00100: chunks 4 (| 0x20 continuation) and 3 -> chars 48+36, 48+3
    assert rle_to_string([100]) == chr(84) + chr(51)
    # a negative difference: [0, 10, 0, 3] -> last value 3 - 10 = -7 -> 5-bit two's complement 25
    assert rle_to_string([0, 10, 0, 3]) == "0:0" + chr(48 + 25)
    assert rle_from_string("0:0" + chr(48 + 25)).tolist() == [0, 10, 0, 3]
    m = rle_decode({"counts": "0:0" + chr(48 + 25), "size": [13, 1]})
    assert m[:, 0].tolist() == [True] * 10 + [False] * 0 + [True] * 3


def test_known_coco_string():
    # produced by pycocotools.mask.encode for a 1000 x 2000 mask with pixel (3, 7) and column
    # 1999 from row 500 on set (checked once against pycocotools 2.0.11, which is not a dependency)
    m = np.zeros((1000, 2000), bool)
    m[500:, 1999] = True
    m[3, 7] = True
    assert rle_encode(m, compressed=True)["counts"] == "kj61`iil1c?"
    assert np.array_equal(rle_decode({"counts": "kj61`iil1c?", "size": [1000, 2000]}), m)


@pytest.mark.parametrize(
    "mask_fn, coco",
    [
        (lambda: (np.arange(35).reshape(7, 5) * 7919 % 11) < 4, "0110000010O00030M00030M0002"),
        (
            lambda: (lambda yy, xx: ((yy - 60) ** 2 + (xx - 90) ** 2 < 900) | ((xx > 150) & (yy < 30)))(
                *np.mgrid[:120, :200]
            ),
            "]V7?V36J6L2M4M2M4M2N2N2N2O0O2N2O0O2N2O000O2O000O2O0000000000000000000000000001N10001N10001N2N101N2N101N2N2N2N3"
            "L3N3L3N4J6Jfb3?n\\L" + "0" * 96,
        ),
    ],
)
def test_matches_pycocotools_strings(mask_fn, coco):
    # strings from pycocotools.mask.encode (2.0.11) for these masks; pycocotools is not a dependency
    m = mask_fn()
    assert rle_encode(m, compressed=True)["counts"] == coco
    assert np.array_equal(rle_decode({"counts": coco, "size": list(m.shape)}), m)


def test_malformed_rle_raises():
    with pytest.raises(ValueError, match="sum to 5"):
        rle_decode({"counts": [1, 3, 1], "size": [3, 2]})
    with pytest.raises(ValueError, match="middle of a value"):
        rle_from_string("1" + chr(48 + 0x20))
    with pytest.raises(ValueError, match="outside"):
        rle_from_string("12~")
    with pytest.raises(ValueError, match="size"):
        rle_decode({"counts": [6], "size": [3]})
