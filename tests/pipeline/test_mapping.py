"""Building maps from a run: appearance patches."""

from __future__ import annotations

import numpy as np

from vslam_fg.pipeline.mapping import appearance_patch


def test_appearance_patch_is_32_block_means_without_corners() -> None:
    img = np.zeros((40, 40), dtype=np.uint8)
    img[:, 20:] = 200  # a vertical edge through the patch centre
    p = appearance_patch(img, np.array([20.0, 20.0]))
    assert p is not None and p.dtype == np.uint8 and p.shape == (32,)
    # rows of the 6x6 grid (corners dropped): left half dark, right half bright
    grid = np.full((6, 6), -1, dtype=np.int64)
    mask = np.ones((6, 6), dtype=bool)
    mask[[0, 0, 5, 5], [0, 5, 0, 5]] = False
    grid[mask] = p
    assert np.all(grid[1:5, :3] == 0) and np.all(grid[1:5, 3:] == 200)


def test_appearance_patch_near_the_border_is_none() -> None:
    img = np.zeros((40, 40), dtype=np.uint8)
    assert appearance_patch(img, np.array([2.0, 20.0])) is None
    assert appearance_patch(img, np.array([20.0, 39.0])) is None


def test_over_budget_landmarks_keep_every_keyframe_usable() -> None:
    """Over the feature budget, each keyframe keeps its most observed landmarks.

    40 keyframes each see 10 landmarks of their own (ids in time order, as a tracker gives
    them) plus the 5 long tracks every keyframe sees; the budget holds 150 of the 405. Thinning
    by id order would empty the first 25 keyframes; the cover keeps at least 2 per keyframe
    (150 - 5 shared = 145 own landmarks over 40 keyframes: 3 or 4 each).
    """
    from vslam_fg.maps import MapSet
    from vslam_fg.maps.params import MapBudget, MapParams
    from vslam_fg.pipeline.mapping import _fit_budget
    from vslam_fg.records import FeatureStream

    row_b = MapSet().features.row_nbytes
    maps = MapSet(MapParams(budget=MapBudget(feature_bytes_max=150 * row_b)))
    shared = np.arange(10_000, 10_005)
    kf_ids = [np.concatenate([np.arange(10 * k, 10 * k + 10), shared]) for k in range(40)]
    # each own landmark observed 3 + (its index in the keyframe) times; the shared ones 400
    obs = np.concatenate(
        [np.repeat(np.arange(10 * k, 10 * k + 10), np.arange(3, 13)) for k in range(40)]
        + [np.repeat(shared, 400)]
    )
    feats = FeatureStream(
        t_ns=np.zeros(obs.shape[0], np.int64), track_id=obs, uv_px=np.zeros((obs.shape[0], 2))
    )
    ids = np.concatenate([np.arange(400), shared])
    keep = _fit_budget(maps, ids, kf_ids, feats)
    assert int(keep.sum()) == 150
    kept = set(ids[keep].tolist())
    assert set(shared.tolist()) <= kept
    per_kf = [len(kept & set(k.tolist())) - 5 for k in kf_ids]
    assert min(per_kf) >= 3
    # within a keyframe the most observed are kept: its highest ids (most observations)
    assert all(10 * k + 9 in kept for k in range(40))
    # under the budget nothing is dropped
    assert _fit_budget(MapSet(), ids, kf_ids, feats).all()
