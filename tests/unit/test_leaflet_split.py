"""Splitting an instance at the notches where two leaflets' outlines cross (synthetic masks)."""

import cv2
import numpy as np

from services.perception.leaflet_split import NotchSplitParams, split_at_notches

# At 2 px/mm, as the classical segmenter's working scale gives at about 0.26 m: the notch split's
# default lengths (close 3 mm, notch 1.5 mm, pieces 1.5 cm²) in pixels.
PARAMS = NotchSplitParams(close_radius_px=6.0, min_notch_px=3.0, max_cut_ratio=4.0, min_piece_px=600)


def two_discs_and_a_neck(neck_px: int) -> np.ndarray:
    mask = np.zeros((120, 220), np.int32)
    cv2.circle(mask, (60, 60), 35, 1, -1)
    cv2.circle(mask, (160, 60), 35, 1, -1)
    mask[60 - neck_px // 2 : 60 + neck_px // 2, 60:160] = 1
    return mask


def serrated_leaf(serration: float, teeth: int) -> np.ndarray:
    """An ovate leaf 60 mm long and 30 mm wide with the scene generator's sawtooth margin."""
    length, half_w = 120, 30
    mask = np.zeros((100, 160), np.int32)
    x = np.arange(length)
    s = x / (length - 1)
    width = half_w * np.sin(np.pi * s) ** 0.7
    saw = (s * teeth) % 1.0
    width = width * (1.0 + serration * (saw - 0.5) * np.sqrt(np.clip(np.sin(np.pi * s), 0.0, 1.0)))
    ys = np.arange(100)[:, None] - 50
    mask[:, 20 : 20 + length] = (np.abs(ys) <= width[None, :]).astype(np.int32)
    return mask


def test_two_discs_joined_by_a_neck_are_two_leaves():
    out = split_at_notches(two_discs_and_a_neck(16), {1: PARAMS})
    assert set(np.unique(out)) == {0, 1, 2}
    left, right = out[:, :95], out[:, 125:]
    # Each disc is one piece, and the pieces together are the whole mask.
    assert len(set(np.unique(left[left > 0]))) == 1 and len(set(np.unique(right[right > 0]))) == 1
    assert left[left > 0][0] != right[right > 0][0]
    assert ((out > 0) == (two_discs_and_a_neck(16) > 0)).all()


def test_overlapping_leaflets_in_a_v_are_two_leaves():
    # Two ellipses crossing at their bases, tips apart: the notch between the tips and the shallower
    # one below where their outlines cross.
    mask = np.zeros((200, 200), np.uint8)
    cv2.ellipse(mask, (80, 110), (70, 28), -60, 0, 360, 1, -1)
    cv2.ellipse(mask, (120, 110), (70, 28), 60, 0, 360, 1, -1)
    out = split_at_notches(mask.astype(np.int32), {1: PARAMS})
    assert len(np.unique(out[out > 0])) == 2


def test_a_serrated_leaf_is_one_leaf():
    for serration, teeth in ((0.3, 7), (0.3, 14), (0.12, 10), (0.0, 0)):
        mask = serrated_leaf(serration, teeth)
        out = split_at_notches(mask, {1: PARAMS})
        assert (out == mask).all(), (serration, teeth)


def test_a_wide_neck_is_no_notch_and_other_instances_are_kept():
    labels = two_discs_and_a_neck(64)  # nearly a stadium: the notches are shallow for their cut
    labels[labels > 0] = 3
    labels[0:10, 0:10] = 1
    out = split_at_notches(labels, {3: PARAMS})
    assert (out == labels).all()
    # A neck that is split keeps its id on one piece and gives the other the next free id.
    labels = two_discs_and_a_neck(16) * 3
    labels[0:10, 0:10] = 1
    out = split_at_notches(labels, {3: PARAMS})
    assert set(np.unique(out)) == {0, 1, 3, 4}
    assert (out[0:10, 0:10] == 1).all()
    # Instances it is not asked about stay whole.
    assert (split_at_notches(labels, {1: PARAMS}) == labels).all()


def test_no_cut_longer_than_a_leaflet_and_no_ragged_pieces():
    from dataclasses import replace

    mask = two_discs_and_a_neck(16)
    # The neck's cut is 16 px long: a cap below it leaves the instance whole.
    assert (split_at_notches(mask, {1: replace(PARAMS, max_cut_px=12.0)}) == mask).all()
    assert len(np.unique(split_at_notches(mask, {1: replace(PARAMS, max_cut_px=40.0)}))) == 3
    # A disc and a ragged blob (a texture fragment of a leaf: a comb of 6-px teeth no closing fills)
    # joined by a neck: the ragged piece is not leaf-shaped, so with the solidity test it stays whole.
    ragged = mask.copy()
    ragged[:, 125:] = 0
    ragged[20:100, 130:210] = 1
    for x in range(136, 210, 14):
        ragged[20:80, x : x + 7] = 0
    assert len(np.unique(split_at_notches(ragged, {1: PARAMS}))) == 3
    out = split_at_notches(ragged, {1: replace(PARAMS, min_piece_solidity=0.9)})
    assert (out == ragged).all()


def test_the_classical_segmenter_splits_two_level_leaflets_only_when_asked():
    from services.perception.segmentation import ClassicalSegmenter, SegmentationConfig

    # Two same-coloured ovate leaflets side by side, crossing at their bases, on soil, all at 0.3 m:
    # no depth step and no neck the seeds see, only the notches of their union.
    h, w = 540, 720
    img = np.empty((h, w, 3), np.uint8)
    img[:] = (40, 60, 90)
    a, b = np.zeros((h, w), np.uint8), np.zeros((h, w), np.uint8)
    cv2.ellipse(a, (330, 300), (110, 42), -55, 0, 360, 1, -1)
    cv2.ellipse(b, (390, 300), (110, 42), 55, 0, 360, 1, -1)
    img[(a | b) > 0] = (60, 150, 70)
    depth = np.full((h, w), 0.3, np.float32)
    fx = 1300.0  # the generator's camera: 1.7 px a mm at the working scale
    plain = ClassicalSegmenter(SegmentationConfig(backend="classical")).segment(img, depth, fx)
    split = ClassicalSegmenter(SegmentationConfig(backend="classical", notch_split=True)).segment(img, depth, fx)
    assert int(plain.labels.max()) == 1
    assert int(split.labels.max()) == 2
    # What only one leaflet covers is mostly one instance, and the two are different instances.
    only_a = split.labels[(a > 0) & (b == 0)]
    only_b = split.labels[(b > 0) & (a == 0)]
    id_a, id_b = np.bincount(only_a).argmax(), np.bincount(only_b).argmax()
    assert id_a > 0 and id_b > 0 and id_a != id_b
    assert (only_a == id_a).mean() > 0.85 and (only_b == id_b).mean() > 0.85
