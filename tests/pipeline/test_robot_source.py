"""RobotSource on a fake link to the emulated robot model, and the latency recorder.

The model steps its physics once per request (10 ms), not on the wall clock, so the arcs are
checked against the model's own counters, and the image ticks against the camera rule.
"""

from __future__ import annotations

import math

import numpy as np

from vslam_fg.estimation.base import PixelObservations, PoseEstimate
from vslam_fg.hardware.emulator import KoalaRobotModel
from vslam_fg.hardware.koala import KoalaDriver, KoalaLinkParams
from vslam_fg.hardware.koala_protocol import KoalaParams
from vslam_fg.hardware.transport import FakeTransport
from vslam_fg.models.noise import WheelNoise
from vslam_fg.models.unicycle import Command
from vslam_fg.pipeline.events import OdometryEvent
from vslam_fg.pipeline.loop import RawReadings, Tick
from vslam_fg.pipeline.robot_source import LatencyRecorder, RobotSource

NO_SLIP = WheelNoise(slip_std_frac=0.0, slip_std_rad_per_sqrt_s=0.0)
#: one encoder pulse of the Koala 2.5 on its nominal wheel, metres
PULSE_M = 2 * math.pi * 0.04125 / 23_400


class _Camera:
    def __init__(self) -> None:
        self.t_ns: list[int] = []

    def observe(self, t_ns: int) -> PixelObservations:
        self.t_ns.append(t_ns)
        return PixelObservations(
            t_ns=t_ns, track_id=np.array([7], np.int64), uv_px=np.array([[320.0, 240.0]])
        )


def _driver() -> tuple[KoalaDriver, KoalaRobotModel]:
    params = KoalaParams(dialect="koala2.5")
    units = params.units("koala2.5")
    model = KoalaRobotModel(
        dialect="koala2.5",
        units=units,
        wheels=units.wheels,
        noise=NO_SLIP,
        rng=np.random.default_rng(0),
        start_pose_xyt=(0.0, 0.0, 0.0),
    )

    def handler(line: bytes) -> bytes:
        model.step()
        return model.handle_line(line)

    link = KoalaLinkParams(watchdog=False, handle_signals=False)
    return KoalaDriver(FakeTransport(handler, name="fake-koala"), params, link), model


def test_arcs_chain_and_images_follow_the_camera_rate() -> None:
    driver, model = _driver()
    cam = _Camera()
    with driver:
        src = RobotSource(driver, cam, period_s=0.01, camera_rate_hz=15.0, odometry_noise=NO_SLIP)
        first = src.first_readings()
        assert first.t_ns == 0 and src.truth_xyt() is None
        arcs: list[OdometryEvent] = []
        for _ in range(40):
            events = src.step(Command(v_mps=0.2, w_radps=0.0))
            assert events is not None
            arcs += [e for e in events if isinstance(e, OdometryEvent)]
        left, right = model.counters()  # the model's own count (no request: no physics step)
    # the arcs chain on the source's clock, one per tick
    assert len(arcs) == 40 and arcs[0].t0_ns == 0
    assert all(a.t0_ns == b.t1_ns for a, b in zip(arcs[1:], arcs[:-1], strict=True))
    assert src.t_ns == arcs[-1].t1_ns
    # the arcs add up to the distance the model's counters counted (straight: no turn)
    counted_m = (left + right) / 2 * PULSE_M
    assert abs(sum(a.ds_m for a in arcs) - counted_m) < 2 * PULSE_M
    assert abs(sum(a.dtheta_rad for a in arcs)) < 1e-3
    # an image at the first tick and wherever floor(t * 15 Hz) steps up, dated at the reading
    t1 = np.array([a.t1_ns for a in arcs])
    t0 = np.array([a.t0_ns for a in arcs])
    due = np.floor(t1 * 1e-9 * 15.0 + 1e-9) > np.floor(t0 * 1e-9 * 15.0 + 1e-9)
    due[0] = True
    assert cam.t_ns == t1[due].tolist()
    assert src.n_images == int(due.sum())


def _tick(i: int, command_ns: int | None, image_ns: int | None) -> Tick:
    est = PoseEstimate(t_ns=i, mean_xyt=np.zeros(3), cov=np.eye(3))
    raw = RawReadings(
        t_ns=i,
        wheel_angles_rl=np.zeros(2),
        image=None,
        truth_xyt=None,
        command_ns=command_ns,
        image_ns=image_ns,
    )
    return Tick(
        index=i,
        events=(),
        wall_s=(),
        cpu_s=(),
        frontend_s=0.0,
        estimate=est,
        command=None,
        truth_xyt=None,
        raw=raw,
    )


def test_latency_pairs_each_image_with_the_next_command() -> None:
    rec = LatencyRecorder()
    ms = 1_000_000
    # tick 0: image at 10 ms; tick 1: command at 13 ms (3 ms) and no image; tick 2: command
    # at 25 ms, image at 30 ms; tick 3: command at 31 ms (1 ms), image at 40 ms (never paired)
    for i, (c, im) in enumerate([(5 * ms, 10 * ms), (13 * ms, None), (25 * ms, 30 * ms)]):
        rec.record(_tick(i, c, im))
    rec.record(_tick(3, 31 * ms, 40 * ms))
    assert rec.latencies_ns == [3 * ms, 1 * ms]
    s = rec.summary()
    assert s["n"] == 2 and s["median_ms"] == 2.0 and s["max_ms"] == 3.0
    assert LatencyRecorder().summary()["median_ms"] is None
