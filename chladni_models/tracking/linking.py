"""Linking of detections into tracks: video frames and before/after image pairs.

Functions
---------
link_video
    Nearest-neighbour linker with memory whose ambiguous subnetworks are solved by a minimum-cost
    assignment (the tracks of trackpy's ``link``, at a fraction of its cost; measured in
    ``docs/recording-format.md``, "Tracks table").
link_pairs
    Predictive Hungarian assignment for the lab's before/after image pairs, where balls move up to a few mm
    between the two images.
"""

from __future__ import annotations

import logging

import numpy as np
import pandas as pd

__all__ = ["link_pairs", "link_video", "predictive_match"]

logger = logging.getLogger(__name__)


def link_video(detections: pd.DataFrame, search_range_px: float, memory: int = 3) -> pd.DataFrame:
    """Link detections across frames into tracks; adds ``particle``.

    Frame by frame, each detection joins the track whose last position is nearest within
    ``search_range_px``; tracks unseen for up to ``memory`` frames stay candidates at their last position.
    Where a detection has several candidate tracks or a track several candidate detections, that
    subnetwork is solved by a minimum total squared distance assignment (as trackpy's linker does), so
    the result is trackpy's for balls that stay apart, at a fraction of the cost.
    """
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial import cKDTree

    out = detections.sort_values("frame", kind="stable").reset_index(drop=True)
    n = len(out)
    particle = np.full(n, -1, np.int64)
    if n == 0:
        out["particle"] = particle
        return out
    frames = out["frame"].to_numpy()
    xy = out[["x_px", "y_px"]].to_numpy(float)
    bounds = np.flatnonzero(np.diff(frames)) + 1
    starts = np.concatenate([[0], bounds])
    stops = np.concatenate([bounds, [n]])
    pos = np.empty((0, 2))
    ids = np.empty(0, np.int64)
    last = np.empty(0, np.int64)
    next_id = 0
    big = 1e18
    for a, b in zip(starts, stops, strict=True):
        f = int(frames[a])
        pts = xy[a:b]
        keep = last >= f - 1 - memory
        pos, ids, last = pos[keep], ids[keep], last[keep]
        assign = np.full(b - a, -1, np.int64)  # index into the active tracks
        if len(pos):
            tree = cKDTree(pos)
            k = 2 if len(pos) > 1 else 1
            d, j = tree.query(pts, k=k, distance_upper_bound=search_range_px)
            d = d.reshape(len(pts), k)
            j = j.reshape(len(pts), k)
            has = np.isfinite(d[:, 0])
            ambiguous = np.isfinite(d[:, 1]) if k > 1 else np.zeros(len(pts), bool)
            claimed = np.bincount(j[has, 0], minlength=len(pos))
            simple = has & ~ambiguous & (claimed[np.minimum(j[:, 0], len(pos) - 1)] == 1)
            assign[simple] = j[simple, 0]
            hard = np.flatnonzero(has & ~simple)
            if len(hard):
                cand = tree.query_ball_point(pts[hard], search_range_px)
                tracks = np.unique(np.concatenate([np.asarray(c, np.int64) for c in cand]))
                tracks = tracks[~np.isin(tracks, assign[simple])]
                if len(tracks):
                    cost = ((pts[hard][:, None, :] - pos[tracks][None, :, :]) ** 2).sum(-1)
                    cost = np.where(cost <= search_range_px**2, cost, big)
                    r, c = linear_sum_assignment(cost)
                    ok = cost[r, c] < big
                    assign[hard[r[ok]]] = tracks[c[ok]]
        matched = assign >= 0
        new = np.flatnonzero(~matched)
        particle[a:b][matched] = ids[assign[matched]]
        pos[assign[matched]] = pts[matched]
        last[assign[matched]] = f
        new_ids = np.arange(next_id, next_id + len(new))
        next_id += len(new)
        particle[a:b][new] = new_ids
        pos = np.vstack([pos, pts[new]])
        ids = np.concatenate([ids, new_ids])
        last = np.concatenate([last, np.full(len(new), f, np.int64)])
    out["particle"] = particle
    return out


def predictive_match(a: np.ndarray, b: np.ndarray, max_step_px: float,
                     neighbours: int = 6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Match balls ``a`` (n x 2, px) to balls ``b`` (m x 2, px) of a later image, where they may have moved far.

    A first Hungarian assignment on squared distances (pairs further than ``max_step_px`` apart are not
    matched) gives the local motion; each ball's expected position is then its position plus the median motion
    of its ``neighbours`` nearest matched neighbours (its own match left out), and the assignment is repeated
    on the distances to the expected positions, within ``max_step_px / 2``.

    Returns
    -------
    match_a, match_b : numpy.ndarray of int
        Indices into ``a`` and ``b`` of the matched pairs.
    expected : numpy.ndarray
        n x 2, each ball of ``a`` moved by the median motion of its neighbours' final matches (``a`` itself
        when fewer than 3 matched).
    """
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial import cKDTree

    a = np.asarray(a, float).reshape(-1, 2)
    b = np.asarray(b, float).reshape(-1, 2)
    match_a = np.empty(0, np.int64)
    match_b = np.empty(0, np.int64)
    pred = a.copy()
    if not len(a) or not len(b):
        return match_a, match_b, pred
    big = 1e12
    for it in range(2):
        d2 = ((pred[:, None, :] - b[None, :, :]) ** 2).sum(-1)
        limit = max_step_px**2 if it == 0 else (max_step_px / 2) ** 2
        cost = np.where(d2 <= limit, d2, big)
        ra, rb = linear_sum_assignment(cost)
        good = cost[ra, rb] < big
        match_a, match_b = ra[good], rb[good]
        if len(match_a) < 3:
            break
        motion = b[match_b] - a[match_a]
        nn = min(neighbours + 1, len(match_a))
        _, idx = cKDTree(a[match_a]).query(a, k=nn)
        idx = np.asarray(idx).reshape(len(a), nn)
        # Leave each ball's own match out of its prediction.
        pred = a + np.median(motion[idx[:, 1:]] if nn > 1 else motion[idx], axis=1)
    return match_a, match_b, pred


def link_pairs(detections: pd.DataFrame, max_step_px: float, neighbours: int = 6) -> pd.DataFrame:
    """Match the balls of each before/after image pair (frames ``2k`` and ``2k + 1``); adds ``particle``.

    A first Hungarian assignment on squared distances (pairs further than ``max_step_px`` apart are not
    matched) gives the local motion; each ball's expected position after the play is then its position plus
    the median motion of its ``neighbours`` nearest matched neighbours, and the assignment is repeated on the
    distances to the expected positions, which resolves most crossings where balls move far
    (:func:`predictive_match`).
    """
    out = detections.copy()
    out["particle"] = -1
    next_id = 0
    frames = out["frame"].to_numpy()
    for k in np.unique(frames // 2):
        ia = np.flatnonzero(frames == 2 * k)
        ib = np.flatnonzero(frames == 2 * k + 1)
        a = out[["x_px", "y_px"]].to_numpy()[ia]
        b = out[["x_px", "y_px"]].to_numpy()[ib]
        match_a, match_b, _ = predictive_match(a, b, max_step_px, neighbours)
        ids_a = np.arange(next_id, next_id + len(ia))
        next_id += len(ia)
        ids_b = np.empty(len(ib), np.int64)
        ids_b[:] = -1
        ids_b[match_b] = ids_a[match_a]
        unmatched = ids_b < 0
        ids_b[unmatched] = np.arange(next_id, next_id + int(unmatched.sum()))
        next_id += int(unmatched.sum())
        out.iloc[ia, out.columns.get_loc("particle")] = ids_a
        out.iloc[ib, out.columns.get_loc("particle")] = ids_b
    out["particle"] = out["particle"].astype(np.int64)
    return out
