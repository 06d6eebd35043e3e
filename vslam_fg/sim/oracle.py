"""The oracle map: the simulator's own groundtruth map, a reference for controller studies.

:func:`oracle_maps` builds a feature map from the world's true landmarks and a topological map
of keyframes at the true poses of the scenario's route, with the noisy pixels of the simulated
camera. With ``appearance="orb"`` each landmark drawn in the keyframes' rendered views also
gets the ORB descriptor of its pixels there (:func:`vslam_fg.sim.render_map.map_from_views`),
so that the rendered camera's re-identification can match the map. It reads groundtruth by
design: it is the simulator's answer, used by tests and by the servoing study's "oracle"
variant to study the controller apart from mapping. No map builder of the pipeline uses it.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import NDArray

from vslam_fg.eval.metrics import interpolate_poses
from vslam_fg.maps import MapSet, should_insert
from vslam_fg.sim.scenario import Scenario
from vslam_fg.sim.sensors import OUTLIER_ID_BASE
from vslam_fg.sim.simulator import simulate

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def oracle_maps(
    scenario: Scenario,
    *,
    seed: int,
    robot_index: int = 0,
    max_seconds: float | None = None,
    pixel_std_px: float | None = None,
    appearance: str = "none",
) -> tuple[MapSet, dict[int, FloatArray]]:
    """Build maps from groundtruth: true landmarks, keyframes at true poses of the route.

    The scenario's route is driven (:func:`vslam_fg.sim.simulator.simulate`); keyframes are
    taken at the true camera poses under the default keyframe policy, with the noisy pixels
    of the simulated front end (outlier tracks removed). A map with no estimation error, for
    tests and for studying the controller apart from mapping.

    Args:
        scenario: the scenario (its route is driven).
        seed: the simulation's seed.
        robot_index: which robot.
        max_seconds: drive only this long (None: the scenario's duration).
        pixel_std_px: override the pixel noise (None: the scenario's).
        appearance: ``none`` (zero appearances) or ``orb`` (descriptors from the
            keyframes' rendered views; landmarks never drawn keep zeros).

    Returns:
        The maps, and each keyframe's true pose (here equal to its map pose).
    """
    if appearance not in ("none", "orb"):
        raise ValueError(f"appearance must be 'none' or 'orb', got {appearance!r}")

    sc = scenario
    if pixel_std_px is not None:
        robots = list(sc.robots)
        robots[robot_index] = dataclasses.replace(
            robots[robot_index],
            pixel_noise=dataclasses.replace(robots[robot_index].pixel_noise, std_px=pixel_std_px),
        )
        sc = dataclasses.replace(sc, robots=tuple(robots))
    if max_seconds is not None:
        sc = dataclasses.replace(sc, max_duration_s=float(max_seconds))
    ds = simulate(sc, seed=seed)
    rd = ds.robots[sc.robots[robot_index].name]
    assert rd.features is not None and rd.groundtruth is not None
    maps = MapSet(origin=robot_index)
    world = sc.world
    maps.add_landmarks(
        landmark_id=world.feature_id,
        xyz_m=world.xyz_m,
        cov=np.broadcast_to(np.eye(3) * 1e-6, (world.feature_id.shape[0], 3, 3)).copy(),
    )
    f = rd.features
    gt = rd.groundtruth
    truth: dict[int, FloatArray] = {}
    t_img = np.unique(f.t_ns)
    img_poses = interpolate_poses(gt, np.asarray(t_img, dtype=np.int64))
    last_pose: FloatArray | None = None
    last_ids: IntArray | None = None
    for t, pose in zip(t_img.tolist(), img_poses, strict=True):
        a, b = np.searchsorted(f.t_ns, [t, t + 1])
        ids = f.track_id[a:b]
        keep = ids < OUTLIER_ID_BASE
        ids, uv = ids[keep], f.uv_px[a:b][keep]
        if ids.shape[0] < 4 or not should_insert(
            maps.params.policy,
            last_pose_xyt=last_pose,
            pose_xyt=pose,
            last_landmark_ids=last_ids,
            landmark_ids=ids,
        ):
            continue
        key = len(truth)
        res = maps.add_keyframe(
            key=key, robot=robot_index, t_ns=int(t), pose_xyt=pose, landmark_id=ids, uv_px=uv
        )
        if res.inserted:
            truth[key] = pose.copy()
            last_pose, last_ids = pose, ids
    if appearance == "orb" and truth:
        from vslam_fg.sim.render_map import map_from_views

        robot = sc.robots[robot_index]
        views = map_from_views(
            world,
            robot.camera,
            robot.mount,
            np.stack(list(truth.values())),
            rng=np.random.default_rng(seed),
            xyz_std_m=0.0,
            max_incidence_deg=sc.features.max_incidence_deg,
        )
        rows = maps.features.rows_of(views.landmark_id)
        maps.add_landmarks(
            landmark_id=views.landmark_id,
            xyz_m=maps.features.xyz_m[rows],
            cov=maps.features.cov[rows],
            appearance=views.descriptors,
        )
    return maps, truth
