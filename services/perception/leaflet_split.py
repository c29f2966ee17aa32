"""Splitting one leaf instance into leaflets where its outline pinches in from two sides.

Neighbouring leaflets of a compound (tomato) leaf often overlap, level and alike in colour, so
neither a depth step nor the seed test's neck keeps them apart; what their union still shows is a
notch on each side where the two outlines cross. A single leaf's outline is convex once its teeth
are closed over, so two deep notches facing each other across a short cut are taken as two leaves.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["split_at_notches", "NotchSplitParams"]


@dataclass(frozen=True)
class NotchSplitParams:
    """All lengths in pixels of the label image (callers convert from metres with the depth)."""

    close_radius_px: float  # closing over the serration teeth before the notches are measured
    min_notch_px: float  # a notch at least this deep (from the convex hull) counts
    max_cut_ratio: float  # cut length at most this share of the sum of the two notches' depths
    min_piece_px: int  # both pieces at least this many pixels
    max_splits: int = 3  # per instance
    max_cut_px: float = np.inf  # no cut longer than this (a leaflet's width)
    min_piece_solidity: float = 0.0  # both pieces at least this convex (after closing): leaflet-shaped


def _disk(radius_px: int) -> np.ndarray:
    r = max(1, radius_px)
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def _solidity(mask: np.ndarray, close_r: int) -> float:
    """Area over convex-hull area of `mask`'s largest outline, teeth closed over (1: convex)."""
    closed = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, _disk(close_r)) if close_r > 0 else mask
    contours, _ = cv2.findContours(closed, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return 0.0
    cnt = max(contours, key=cv2.contourArea)
    hull_area = cv2.contourArea(cv2.convexHull(cnt))
    return float(cv2.contourArea(cnt) / hull_area) if hull_area > 0 else 0.0


def _notches(mask: np.ndarray, close_r: int, min_depth_px: float) -> tuple[np.ndarray, np.ndarray]:
    """The deep notches of `mask`'s outer outline after closing: (points (K, 2) as x, y; depths (K,))."""
    closed = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, _disk(close_r)) if close_r > 0 else mask
    contours, _ = cv2.findContours(closed, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros((0, 2), np.int32), np.zeros(0, np.float32)
    cnt = max(contours, key=cv2.contourArea)
    if len(cnt) < 8:
        return np.zeros((0, 2), np.int32), np.zeros(0, np.float32)
    hull = cv2.convexHull(cnt, returnPoints=False)
    try:
        defects = cv2.convexityDefects(cnt, hull)
    except cv2.error:  # a self-touching outline: no notches to trust
        return np.zeros((0, 2), np.int32), np.zeros(0, np.float32)
    if defects is None:
        return np.zeros((0, 2), np.int32), np.zeros(0, np.float32)
    d = defects.reshape(-1, 4)
    depth = d[:, 3].astype(np.float32) / 256.0
    keep = depth >= min_depth_px
    return cnt[d[keep, 2], 0].astype(np.int32), depth[keep]


def _best_cut(mask: np.ndarray, p: NotchSplitParams) -> np.ndarray | None:
    """The pieces' labels (1, 2; 0 outside and on the cut) for the best cut of `mask`, or None."""
    close_r = int(round(p.close_radius_px))
    pts, depth = _notches(mask, close_r, p.min_notch_px)
    if len(pts) < 2:
        return None
    a_idx, b_idx = np.triu_indices(len(pts), 1)
    cut = np.hypot(*(pts[a_idx] - pts[b_idx]).T)
    ratio = cut / (depth[a_idx] + depth[b_idx])
    ratio[cut > p.max_cut_px] = np.inf
    pieces: np.ndarray | None = None
    for k in np.argsort(ratio, kind="stable"):  # the sharpest pinch first; the first cut that works wins
        if ratio[k] > p.max_cut_ratio:
            break
        line = np.zeros_like(mask)
        cv2.line(line, (int(pts[a_idx[k], 0]), int(pts[a_idx[k], 1])), (int(pts[b_idx[k], 0]), int(pts[b_idx[k], 1])), 1, 1)
        on = line > 0
        # The cut runs through the leaf, not around it across background.
        if mask[on].mean() < 0.8:
            continue
        cut_mask = mask.copy()
        cut_mask[on] = 0
        _, comp, stats, _ = cv2.connectedComponentsWithStats(cut_mask, connectivity=4)
        big = np.nonzero(stats[1:, cv2.CC_STAT_AREA] >= p.min_piece_px)[0] + 1
        if len(big) != 2:
            continue
        if p.min_piece_solidity > 0 and min(_solidity((comp == big[0]).astype(np.uint8), close_r),
                                            _solidity((comp == big[1]).astype(np.uint8), close_r)) < p.min_piece_solidity:
            continue
        pieces = np.zeros(mask.shape, np.int32)
        pieces[comp == big[0]] = 1
        pieces[comp == big[1]] = 2
        break
    if pieces is None:
        return None
    # Crumbs the cut chipped off (a tooth) go to the piece nearest them.
    rest = (mask > 0) & (pieces == 0)
    if rest.any():
        _, nearest = cv2.distanceTransformWithLabels((pieces == 0).astype(np.uint8), cv2.DIST_L2, 3,
                                                     labelType=cv2.DIST_LABEL_PIXEL)
        ys, xs = np.nonzero(pieces > 0)
        values = pieces[ys, xs]
        pieces[rest] = values[nearest[rest] - 1]
    return pieces


def split_at_notches(labels: np.ndarray, params_for: dict[int, NotchSplitParams]) -> np.ndarray:
    """`labels` (int, 0 background) with each instance in `params_for` split at its notches into up to
    `max_splits + 1` pieces; new pieces get new ids above the largest. Instances not named are kept."""
    out = labels.astype(np.int32, copy=True)
    next_id = int(out.max()) + 1
    if not params_for:
        return out
    # Every instance's bounding box in one pass (its pieces stay inside it).
    ys, xs = np.nonzero(out > 0)
    ids = out[ys, xs]
    y_lo, x_lo = np.full(next_id, out.shape[0]), np.full(next_id, out.shape[1])
    y_hi, x_hi = np.full(next_id, -1), np.full(next_id, -1)
    np.minimum.at(y_lo, ids, ys)
    np.minimum.at(x_lo, ids, xs)
    np.maximum.at(y_hi, ids, ys)
    np.maximum.at(x_hi, ids, xs)
    for leaf_id, p in params_for.items():
        if not 0 < leaf_id < len(y_hi) or y_hi[leaf_id] < 0:
            continue
        pad = int(np.ceil(p.close_radius_px)) + 2
        y0, x0 = max(0, int(y_lo[leaf_id]) - pad), max(0, int(x_lo[leaf_id]) - pad)
        y1, x1 = min(out.shape[0], int(y_hi[leaf_id]) + pad + 1), min(out.shape[1], int(x_hi[leaf_id]) + pad + 1)
        view = out[y0:y1, x0:x1]
        queue = [leaf_id]
        splits = 0
        while queue and splits < p.max_splits:
            current = queue.pop()
            mask = (view == current).astype(np.uint8)
            if int(mask.sum()) < 2 * p.min_piece_px:
                continue
            pieces = _best_cut(mask, p)
            if pieces is None:
                continue
            view[mask > 0] = 0
            view[pieces == 1] = current
            view[pieces == 2] = next_id
            queue += [current, next_id]
            next_id += 1
            splits += 1
    return out
