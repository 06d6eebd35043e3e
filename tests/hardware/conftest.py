"""Shared set-ups of the hardware tests: an emulated robot model behind a fake transport."""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from vslam_fg.hardware.emulator import KoalaRobotModel
from vslam_fg.hardware.koala_protocol import Dialect, KoalaParams
from vslam_fg.hardware.transport import FakeTransport
from vslam_fg.models.noise import WheelNoise

NO_SLIP = WheelNoise(slip_std_frac=0.0, slip_std_rad_per_sqrt_s=0.0)


def robot_model(
    dialect: Dialect = "koala2.5",
    *,
    counters0: tuple[int, int] = (0, 0),
    noise: WheelNoise = NO_SLIP,
    seed: int = 0,
) -> KoalaRobotModel:
    """A robot model with the nominal units of its dialect."""
    units = KoalaParams(dialect=dialect).units(dialect)
    return KoalaRobotModel(
        dialect=dialect,
        units=units,
        wheels=units.wheels,
        noise=noise,
        rng=np.random.default_rng(seed),
        start_pose_xyt=(0.0, 0.0, 0.0),
        counters0=counters0,
    )


def fake_link(
    model: KoalaRobotModel,
    *,
    steps_per_request: int = 1,
    filter_reply: Callable[[bytes, bytes], bytes | None] | None = None,
) -> FakeTransport:
    """A fake transport answered by ``model``; each request advances its physics.

    ``filter_reply(request_line, reply)`` may replace the reply (None: no reply).
    """

    def handler(line: bytes) -> bytes | None:
        for _ in range(steps_per_request):
            model.step()
        reply = model.handle_line(line)
        return filter_reply(line, reply) if filter_reply else reply

    return FakeTransport(handler, name="fake-koala")


@pytest.fixture
def make_model() -> Callable[..., KoalaRobotModel]:
    """Fixture: :func:`robot_model`."""
    return robot_model


@pytest.fixture
def make_link() -> Callable[..., FakeTransport]:
    """Fixture: :func:`fake_link`."""
    return fake_link


@pytest.fixture
def sigint_interrupts() -> Iterator[None]:
    """Ctrl-C raises KeyboardInterrupt during the test, as in a shell's foreground job.

    A process started in the background by a non-interactive shell (``cmd &``) inherits
    SIGINT *ignored*, and the driver rightly keeps it ignored; the tests that send SIGINT
    install Python's default handler for their duration.
    """
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
