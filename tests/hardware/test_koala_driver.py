"""The Koala driver over a fake transport: retries, resync, dialects, odometry, safety."""

from __future__ import annotations

import logging
import os
import signal
import time
from collections.abc import Callable

import numpy as np
import pytest

from vslam_fg.errors import DeviceError
from vslam_fg.hardware.emulator import KoalaRobotModel
from vslam_fg.hardware.koala import DeviceTimeout, KoalaDriver, KoalaLinkParams, Watchdog
from vslam_fg.hardware.koala_protocol import INT32_MAX, KoalaParams, WheelSpeeds
from vslam_fg.hardware.transport import FakeTransport
from vslam_fg.models.noise import WheelNoise

MakeModel = Callable[..., KoalaRobotModel]
MakeLink = Callable[..., FakeTransport]

#: Short timeouts: the fake transport never blocks, the watchdog tests sleep for real.
LINK = KoalaLinkParams(timeout_s=0.01, retries=2, settle_s=0.0, deadline_s=0.05)
#: Time the watchdog thread may take to notice and send, seconds.
WATCHDOG_SLACK_S = 0.1


def _driver(link: FakeTransport, **params: object) -> KoalaDriver:
    return KoalaDriver(link, KoalaParams(**params), LINK)  # type: ignore[arg-type]


@pytest.mark.parametrize("dialect", ["koala2.5", "classic"])
def test_connect_detects_the_dialect(
    dialect: str, make_model: MakeModel, make_link: MakeLink
) -> None:
    model = make_model(dialect)
    link = make_link(model)
    drv = _driver(link)
    info = drv.connect()
    assert info.dialect == info.detected == dialect
    assert info.firmware == ("A-02" if dialect == "koala2.5" else "5.2,5.0")
    assert info.units.pulses_per_rev == (23_400 if dialect == "koala2.5" else 5_760)
    # zero speeds first, then the counters with the dialect's letter
    assert list(link.written)[-2:] == [b"D,0,0", b"P" if dialect == "koala2.5" else b"H"]


def test_forced_dialect_wins_and_warns(
    make_model: MakeModel, make_link: MakeLink, caplog: pytest.LogCaptureFixture
) -> None:
    drv = _driver(make_link(make_model("classic")), dialect="classic")
    assert drv.connect().dialect == "classic"
    drv = _driver(make_link(make_model("classic")), dialect="koala2.5")
    with caplog.at_level(logging.WARNING), pytest.raises(DeviceTimeout, match="P"):
        drv.connect()  # the classic robot does not know P: z,Protocol error
    assert "looks like a classic Koala" in caplog.text


def test_timeout_then_retry(make_model: MakeModel, make_link: MakeLink) -> None:
    model = make_model()
    dropped: list[bytes] = []

    def drop_first_p(line: bytes, reply: bytes) -> bytes | None:
        if line == b"P" and not dropped:
            dropped.append(line)
            return None
        return reply

    link = make_link(model, filter_reply=drop_first_p)
    drv = _driver(link)
    drv.connect()  # its counter read is the dropped one
    assert dropped == [b"P"]
    assert list(link.written).count(b"P") == 2


@pytest.mark.parametrize(
    "garbage",
    [b"p,1,\xfe\r\n", b"q,1,2\r\n", b"p,1\r\n", b"p,1#,2\r\n", b"e,0,0\r\n"],
)
def test_garbled_reply_resyncs(garbage: bytes, make_model: MakeModel, make_link: MakeLink) -> None:
    model = make_model()
    sent: list[bytes] = []

    def garble_once(line: bytes, reply: bytes) -> bytes | None:
        if line == b"P" and not sent:
            sent.append(garbage)
            return garbage + reply  # junk, then a valid line that the resync flushes
        return reply

    link = make_link(model, filter_reply=garble_once)
    drv = _driver(link)
    drv.connect()
    assert sent == [garbage]
    assert list(link.written).count(b"P") == 2  # resent after the flush


def test_bounded_retries_then_a_one_line_error(make_model: MakeModel, make_link: MakeLink) -> None:
    link = make_link(make_model(), filter_reply=lambda line, r: None if line == b"E" else r)
    drv = _driver(link)
    drv.connect()
    with pytest.raises(DeviceTimeout) as info:
        drv.read_speeds()
    msg = str(info.value)
    assert msg.startswith("fake-koala: no valid reply to E (read_speed) after 3 attempts")
    assert "\n" not in msg
    assert list(link.written).count(b"E") == 1 + LINK.retries

    junk = make_link(
        make_model(), filter_reply=lambda line, r: b"e,\xff\r\n" if line == b"E" else r
    )
    drv = _driver(junk)
    drv.connect()
    with pytest.raises(DeviceTimeout, match=r"received b'e,\\xff'"):
        drv.read_speeds()


def test_disconnect_is_a_device_error_naming_the_device(
    make_model: MakeModel, make_link: MakeLink, caplog: pytest.LogCaptureFixture
) -> None:
    link = make_link(make_model())
    with pytest.raises(DeviceError, match=r"^fake-koala: .*disconnected"):
        with KoalaDriver(link, KoalaParams(), LINK) as drv:
            drv.set_velocity(0.1, 0.0)
            link.disconnect()
            drv.read_counters()
    assert "cannot stop the motors" in caplog.text
    assert link.closed


def test_velocity_commands_and_limits(make_model: MakeModel, make_link: MakeLink) -> None:
    model = make_model()
    drv = _driver(make_link(model))
    drv.connect()
    sent = drv.set_velocity(0.25, 0.0)
    assert (sent.left, sent.right) == (226, 226) and model.speeds == (226, 226)
    sent = drv.set_velocity(2.0, 0.0)
    assert sent.clipped and model.speeds == (361, 361)
    drv.set_wheel_speeds(WheelSpeeds(left=-10_000, right=50))
    assert model.speeds == (-361, 50)
    v, w = drv.read_velocity()
    assert (v, w) == pytest.approx(drv.units.speeds_to_velocity(-361, 50))
    drv.set_pid(10, 2, 1)
    assert model.pid == (10, 2, 1)
    drv.stop()
    assert model.speeds == (0, 0)


def test_counters_unwrap_across_the_32_bit_wrap(make_model: MakeModel, make_link: MakeLink) -> None:
    """Start 1000 pulses below 2^31 and drive forward 300 pulses per request."""
    model = make_model(counters0=(INT32_MAX - 1000, INT32_MAX - 1000))
    drv = _driver(make_link(model))
    drv.connect()
    drv.set_wheel_speeds(WheelSpeeds(left=300, right=300))
    raw, unwrapped = [], []
    for _ in range(8):
        a = drv.read_wheel_angles()
        raw.append(model.counters()[0])
        unwrapped.append(a.counters_lr[0])
    assert min(raw) < 0 < max(raw)  # the robot's counter wrapped
    assert np.all(np.diff(unwrapped) == 300)
    assert a.angles_rl[0] == pytest.approx(a.counters_lr[1] * drv.units.rad_per_pulse)


def test_set_counters_keeps_the_odometry_continuous(
    make_model: MakeModel, make_link: MakeLink
) -> None:
    model = make_model()
    drv = _driver(make_link(model))
    drv.connect()
    drv.set_wheel_speeds(WheelSpeeds(left=100, right=100))
    a0 = drv.read_wheel_angles()
    drv.set_counters(0, 0)  # a read and a set: two more periods driven
    a1 = drv.read_wheel_angles()
    assert model.counters() == (100, 100)  # the robot's were reset
    # 3 periods driven since a0; the one of the set request itself is lost
    assert a1.counters_lr[0] - a0.counters_lr[0] == 200


def test_implausible_counter_jump_is_read_again(
    make_model: MakeModel, make_link: MakeLink, caplog: pytest.LogCaptureFixture
) -> None:
    model = make_model()
    flipped: list[bytes] = []

    def flip_a_digit(line: bytes, reply: bytes) -> bytes | None:
        if line == b"P" and len(flipped) == 0 and model.counters()[0] > 0:
            flipped.append(reply)
            return b"p,99" + reply[2:]  # digits garbled: passes the decoder
        return reply

    drv = _driver(make_link(model, filter_reply=flip_a_digit))
    drv.connect()
    drv.set_wheel_speeds(WheelSpeeds(left=50, right=50))
    with caplog.at_level(logging.WARNING):
        a = drv.read_wheel_angles()
    assert flipped and "jumped" in caplog.text
    assert a.counters_lr == model.counters()


def test_read_odometry_gives_the_models_arcs(make_model: MakeModel, make_link: MakeLink) -> None:
    model = make_model()
    drv = _driver(make_link(model))
    drv.connect()
    assert len(drv.read_odometry(WheelNoise())) == 0
    drv.set_velocity(0.2, 0.0)
    step = drv.read_odometry(WheelNoise())
    assert len(step) == 1
    # each request steps the physics, then answers: one 10 ms step at 181 pulses per 10 ms
    assert step.ds_m[0] == pytest.approx(181 / drv.units.pulses_per_m)
    assert step.cov.shape == (1, 2, 2)


# --------------------------------------------------------------------------- safety


def test_watchdog_fires_once_per_stall() -> None:
    fired: list[float] = []
    dog = Watchdog(0.05, lambda: fired.append(time.monotonic()), name="test-watchdog")
    dog.start()
    try:
        t0 = time.monotonic()
        dog.kick(armed=True)
        time.sleep(0.15)
        assert len(fired) == 1 and fired[0] - t0 == pytest.approx(0.05, abs=WATCHDOG_SLACK_S)
        dog.kick(armed=False)
        time.sleep(0.1)
        assert len(fired) == 1  # disarmed: a stopped robot needs no stop
        for _ in range(5):  # kicks within the deadline keep it quiet
            dog.kick(armed=True)
            time.sleep(0.01)
        assert len(fired) == 1
    finally:
        dog.stop()


def test_watchdog_stops_a_robot_whose_loop_stalls(
    make_model: MakeModel, make_link: MakeLink
) -> None:
    model = make_model()
    with KoalaDriver(make_link(model), KoalaParams(), LINK) as drv:
        drv.set_velocity(0.2, 0.0)
        t_cmd = time.monotonic_ns()
        time.sleep(LINK.deadline_s + WATCHDOG_SLACK_S)  # the loop stalls
        assert model.speeds == (0, 0)
        last = model.speed_log[-1]
        assert (last.left, last.right) == (0, 0)
        assert (last.t_ns - t_cmd) * 1e-9 <= LINK.deadline_s + WATCHDOG_SLACK_S


def test_exception_in_the_block_stops_the_motors(
    make_model: MakeModel, make_link: MakeLink
) -> None:
    model = make_model()
    link = make_link(model)
    with pytest.raises(ZeroDivisionError), KoalaDriver(link, KoalaParams(), LINK) as drv:
        drv.set_velocity(0.2, 0.1)
        _ = 1 / 0
    assert model.speeds == (0, 0) and link.closed


def test_sigint_stops_the_motors_then_interrupts(
    make_model: MakeModel, make_link: MakeLink, sigint_interrupts: None
) -> None:
    model = make_model()
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt), KoalaDriver(make_link(model), KoalaParams(), LINK) as d:
        d.set_velocity(0.2, 0.0)
        assert signal.getsignal(signal.SIGINT) == d._on_signal
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(1.0)  # the handler raises long before
    assert model.speeds == (0, 0)
    assert signal.getsignal(signal.SIGINT) is before


def test_an_ignored_sigint_stops_the_motors_and_stays_ignored(
    make_model: MakeModel, make_link: MakeLink
) -> None:
    """A process that inherited SIGINT ignored (``nohup``, ``cmd &``): Ctrl-C still stops the
    wheels, and does not end the program."""
    model = make_model()
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with KoalaDriver(make_link(model), KoalaParams(), LINK) as d:
            d.set_velocity(0.2, 0.0)
            assert model.speeds != (0, 0)
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.2)
            assert model.speeds == (0, 0)
        assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, old)


def test_sigterm_handler_stops_then_exits_143(make_model: MakeModel, make_link: MakeLink) -> None:
    model = make_model()
    with KoalaDriver(make_link(model), KoalaParams(), LINK) as drv:
        drv.set_velocity(0.2, 0.0)
        with pytest.raises(SystemExit) as info:
            drv._on_signal(signal.SIGTERM, None)
        assert info.value.code == 143
        assert model.speeds == (0, 0)
