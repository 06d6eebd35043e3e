"""A Koala on a pseudo-terminal, driven by the simulator's physics, with injected faults.

:class:`KoalaRobotModel` is the robot: it parses commands in its dialect
(:func:`~vslam_fg.hardware.koala_protocol.decode_command`), holds the commanded wheel speeds,
and moves the true pose with :func:`vslam_fg.sim.robot.encoder_step` (wheel slip included),
one 10 ms physics step at a time; its counters count the encoder pulses (signed 32-bit,
wrapping). Its speed controller is ideal: the wheels turn at the commanded speed at once.
Commanded to stand still, it stands still (the random-walk slip is not applied at rest).

:class:`KoalaEmulator` puts the model behind a pty pair (``os.openpty``), answers on the master
side from a background thread, and gives the slave's path (``device_path``) to the real
driver. Its clock is the wall clock (``fast=False``; the physics catches up before each
request and every physics step) or, in fast mode, advances ``fast_step_s`` at each request
(tests). It records every speed command it applied, with times, and the true trajectory.

Faults (:class:`Fault`), each on the matching requests after ``after`` of them passed:

- ``drop``: the line is lost before the robot: not applied, no reply;
- ``garble``: applied; the reply is corrupted so that it cannot decode (a byte above 0x7F,
  the wrong letter, a wrong field count, or junk in a field);
- ``stall``: applied, but no reply (a robot whose transmit side hangs);
- ``slow``: applied, the reply comes ``delay_s`` late (the robot handles nothing meanwhile);
- ``disconnect``: the pty is closed, as if the cable were pulled.

An unknown command is answered ``z,Protocol error`` (an emulator convention).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import os
import select
import threading
import time
import tty
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from vslam_fg.errors import ConfigError
from vslam_fg.hardware.koala_protocol import (
    LETTERS,
    N_REPLY_FIELDS,
    NOMINAL,
    REPLY_EOL,
    CommandError,
    CommandName,
    Dialect,
    KoalaParams,
    KoalaUnits,
    Request,
    decode_command,
    encode_reply,
    wrap_counter,
)
from vslam_fg.models.noise import WheelNoise
from vslam_fg.models.unicycle import WheelParams, wheels_to_unicycle
from vslam_fg.records import Trajectory
from vslam_fg.sim.robot import encoder_step
from vslam_fg.sim.scenario import RobotConfig, load_scenario

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

FaultKind = Literal["drop", "garble", "stall", "slow", "disconnect"]
FAULT_KINDS: tuple[FaultKind, ...] = ("drop", "garble", "stall", "slow", "disconnect")

#: Firmware versions the emulator reports (the Koala 2.5 manual's example, and a classic
#: BIOS/protocol pair).
VERSIONS: dict[Dialect, tuple[str, ...]] = {"koala2.5": ("A-02",), "classic": ("5.2", "5.0")}
_PROTOCOL_ERROR = b"z,Protocol error" + REPLY_EOL


@dataclass(frozen=True, kw_only=True)
class Fault:
    """A fault to inject on requests.

    Attributes:
        kind: ``drop``, ``garble``, ``stall``, ``slow`` or ``disconnect``.
        command: only requests with this command letter (upper case) count; None: all.
        after: matching requests let through before the fault starts.
        count: matching requests it affects (``disconnect``: ignored).
        delay_s: the reply delay of ``slow``, seconds.
    """

    kind: FaultKind
    command: str | None = None
    after: int = 0
    count: int = 1
    delay_s: float = 0.2

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ConfigError(f"fault kind must be one of {FAULT_KINDS}, got {self.kind!r}")
        if self.after < 0 or self.count < 1:
            raise ConfigError(f"fault needs after >= 0 and count >= 1, got {self}")
        if not (math.isfinite(self.delay_s) and self.delay_s >= 0):
            raise ConfigError(f"delay_s must be >= 0, got {self.delay_s}")


@dataclass(frozen=True, kw_only=True)
class SpeedRecord:
    """One speed command the emulated robot applied.

    Attributes:
        t_ns: host monotonic clock when it was applied (``time.monotonic_ns``).
        t_sim_ns: emulator clock, nanoseconds since the start.
        left: left wheel speed, pulses per speed period.
        right: right wheel speed, pulses per speed period.
    """

    t_ns: int
    t_sim_ns: int
    left: int
    right: int


@dataclass(frozen=True, kw_only=True)
class EmulatorParams:
    """How the emulator runs.

    Attributes:
        fast: advance the clock by ``fast_step_s`` per request instead of by wall time.
        fast_step_s: clock advance per request in fast mode, seconds.
        physics_dt_s: physics step (the robot's speed-control period), seconds.
        counters0: initial (left, right) counters, pulses (wrap tests start near 2^31).
        start_pose_xyt: initial ``world_T_robot`` (None: the robot configuration's).
        max_records: the speed and pose histories keep this many latest entries (the
            default holds one hour of 10 ms poses, 14 MB).
    """

    fast: bool = False
    fast_step_s: float = 0.01
    physics_dt_s: float = 0.01
    counters0: tuple[int, int] = (0, 0)
    start_pose_xyt: tuple[float, float, float] | None = None
    max_records: int = 360_000

    def __post_init__(self) -> None:
        for name in ("fast_step_s", "physics_dt_s"):
            val = getattr(self, name)
            if not (math.isfinite(val) and val > 0):
                raise ConfigError(f"{name} must be positive, got {val}")
        if self.max_records < 1:
            raise ConfigError(f"max_records must be >= 1, got {self.max_records}")


class KoalaRobotModel:
    """The emulated robot: command handling, counters and physics (no I/O, no threads).

    Args:
        dialect: the dialect it speaks.
        units: its encoders and speed unit.
        wheels: its true wheel geometry (the physics).
        noise: wheel slip.
        rng: the slip's random source.
        start_pose_xyt: initial true pose.
        counters0: initial (left, right) counters.
        physics_dt_s: physics step, seconds.
        max_records: history length.
    """

    def __init__(
        self,
        *,
        dialect: Dialect,
        units: KoalaUnits,
        wheels: WheelParams,
        noise: WheelNoise,
        rng: np.random.Generator,
        start_pose_xyt: Sequence[float],
        counters0: tuple[int, int] = (0, 0),
        physics_dt_s: float = 0.01,
        max_records: int = 360_000,
    ) -> None:
        self.dialect = dialect
        self.units = units
        self.wheels = wheels
        self.noise = noise
        self.rng = rng
        self.physics_dt_s = physics_dt_s
        self.pose_xyt = np.asarray(start_pose_xyt, dtype=np.float64).copy()
        self.t_sim_ns = 0
        self._dt_ns = round(physics_dt_s * 1e9)
        self._pulses = [float(counters0[0]), float(counters0[1])]  # left, right; unwrapped
        self._offset = [0, 0]
        self.speeds = (0, 0)  # left, right, pulses per speed period
        self.pid = (0, 0, 0)
        self.speed_log: collections.deque[SpeedRecord] = collections.deque(maxlen=max_records)
        # the true poses, preallocated as a ring buffer
        self._pose_t_ns = np.zeros(max_records, dtype=np.int64)
        self._pose_xyt = np.zeros((max_records, 3), dtype=np.float64)
        self._n_poses = 0
        self._log_pose()

    # physics -----------------------------------------------------------------

    def step(self) -> None:
        """Advance one physics step under the commanded speeds.

        A robot whose wheels are commanded to stand still does not move: the simulator's
        random-walk slip (``slip_std_rad_per_sqrt_s``) is not applied at rest.
        """
        u = self.units
        if self.speeds == (0, 0):
            self.t_sim_ns += self._dt_ns
            self._log_pose()
            return
        wl, wr = (float(x) for x in u.speed_to_radps(np.array(self.speeds, dtype=np.float64)))
        v, w = wheels_to_unicycle(self.wheels, wr, wl)
        pose, (dphi_r, dphi_l), _ = encoder_step(
            self.rng, self.wheels, self.noise, self.pose_xyt, float(v), float(w), self.physics_dt_s
        )
        self.pose_xyt = pose
        self._pulses[0] += dphi_l / u.rad_per_pulse
        self._pulses[1] += dphi_r / u.rad_per_pulse
        self.t_sim_ns += self._dt_ns
        self._log_pose()

    def _log_pose(self) -> None:
        i = self._n_poses % self._pose_t_ns.shape[0]
        self._pose_t_ns[i] = self.t_sim_ns
        self._pose_xyt[i] = self.pose_xyt
        self._n_poses += 1

    def trajectory(self) -> Trajectory:
        """The latest true poses, one per physics step, oldest first (emulator clock)."""
        cap = self._pose_t_ns.shape[0]
        n = min(self._n_poses, cap)
        order = (np.arange(n) + (self._n_poses - n)) % cap
        return Trajectory(t_ns=self._pose_t_ns[order].copy(), pose_xyt=self._pose_xyt[order].copy())

    def advance_to(self, t_sim_ns: int) -> None:
        """Step the physics up to ``t_sim_ns`` (whole steps)."""
        while self.t_sim_ns + self._dt_ns <= t_sim_ns:
            self.step()

    def counters(self) -> tuple[int, int]:
        """The (left, right) counters as the robot prints them (signed 32-bit)."""
        return (
            wrap_counter(math.floor(self._pulses[0] + 1e-6) + self._offset[0]),
            wrap_counter(math.floor(self._pulses[1] + 1e-6) + self._offset[1]),
        )

    # protocol ----------------------------------------------------------------

    def handle(self, req: Request) -> bytes:
        """Apply a parsed command and return the reply bytes."""
        if req.name == "version":
            return encode_reply(req, VERSIONS[self.dialect])
        if req.name == "set_speed":
            self.speeds = (req.args[0], req.args[1])
            self.speed_log.append(
                SpeedRecord(
                    t_ns=time.monotonic_ns(),
                    t_sim_ns=self.t_sim_ns,
                    left=req.args[0],
                    right=req.args[1],
                )
            )
            return encode_reply(req)
        if req.name == "read_speed":
            return encode_reply(req, self.speeds)
        if req.name == "read_counters":
            return encode_reply(req, self.counters())
        if req.name == "set_counters":
            now = self.counters()
            for i in range(2):
                self._offset[i] += req.args[i] - now[i]
            return encode_reply(req)
        self.pid = (req.args[0], req.args[1], req.args[2])
        return encode_reply(req)

    def handle_line(self, line: bytes) -> bytes:
        """Parse and apply a command line; return the reply (``z,...`` if unparseable)."""
        try:
            req = decode_command(self.dialect, line)
        except CommandError as exc:
            log.info("emulator: %s", exc)
            return _PROTOCOL_ERROR
        return self.handle(req)


def _garble(rng: np.random.Generator, reply: bytes, name: CommandName | None) -> bytes:
    """Corrupt a reply so that it cannot decode (see the module docstring)."""
    body = bytearray(reply.rstrip(b"\r\n"))
    fixed = name is not None and N_REPLY_FIELDS[name] is not None
    variants = ["high_byte", "letter", "fields"] + (["junk"] if fixed else [])
    kind = variants[int(rng.integers(len(variants)))]
    if kind == "high_byte":
        body[int(rng.integers(len(body)))] = 0x80 | int(rng.integers(0x80))
    elif kind == "letter":
        others = [c for c in b"abcdefghijklmnopqrstuvwxy" if c != body[0]]
        body[0] = others[int(rng.integers(len(others)))]
    elif kind == "fields":
        if fixed:
            body += b",7"
        else:  # a version reply: no fields at all
            body = body[:1]
    else:
        pos = 1 + int(rng.integers(len(body)))  # after the letter
        body[pos:pos] = b"#"
    return bytes(body) + REPLY_EOL


class _ArmedFault:
    def __init__(self, fault: Fault) -> None:
        self.fault = fault
        self.seen = 0

    def matches(self, letter: str) -> bool:
        return self.fault.command is None or self.fault.command == letter

    def hit(self) -> bool:
        """Count a matching request; True when the fault applies to it."""
        self.seen += 1
        return self.fault.after < self.seen <= self.fault.after + self.fault.count

    @property
    def spent(self) -> bool:
        return self.seen >= self.fault.after + self.fault.count


@dataclass
class _Stats:
    requests: int = 0
    faults: dict[str, int] = field(default_factory=dict)
    first_fault_t_ns: int | None = None


class KoalaEmulator:
    """A Koala on a pty pair, answering from a background thread.

    Use :func:`start_emulator` or :func:`run_emulator` to build one.

    Args:
        model: the robot.
        params: clock mode and histories.
        rng: the fault draws' random source (garbled bytes).
        faults: faults armed from the start.

    Attributes:
        device_path: the slave side's path (``/dev/pts/N``), for the driver.
    """

    def __init__(
        self,
        model: KoalaRobotModel,
        params: EmulatorParams,
        rng: np.random.Generator,
        faults: Sequence[Fault] = (),
    ) -> None:
        self._model = model
        self._params = params
        self._rng = rng
        self._lock = threading.Lock()
        self._faults = [_ArmedFault(f) for f in faults]
        self._stats = _Stats()
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no CR/LF translation, before anyone opens it
        self.device_path = os.ttyname(self._slave)
        self._wake_r, self._wake_w = os.pipe()
        self._stop = threading.Event()
        self._disconnect_now = False
        self._closed = False
        self.disconnected_t_ns: int | None = None
        self._t0_ns = time.monotonic_ns()
        self._thread = threading.Thread(
            target=self._run, name=f"koala-emulator {self.device_path}", daemon=True
        )
        self._thread.start()

    # public --------------------------------------------------------------------

    @property
    def dialect(self) -> Dialect:
        """The dialect it speaks."""
        return self._model.dialect

    @property
    def units(self) -> KoalaUnits:
        """Its encoders and speed unit."""
        return self._model.units

    def describe(self) -> str:
        """One line for the CLI: the dialect, the device path and the clock mode."""
        mode = "fast clock" if self._params.fast else "wall clock"
        return (
            f"{self.dialect} Koala emulator on {self.device_path} "
            f"({NOMINAL[self.dialect].baud} baud 8-N-1, {mode})"
        )

    def inject(self, fault: Fault) -> None:
        """Arm a fault; ``after`` counts matching requests from now."""
        with self._lock:
            self._faults.append(_ArmedFault(fault))

    def clear_faults(self) -> None:
        """Disarm every fault."""
        with self._lock:
            self._faults.clear()

    def disconnect(self) -> None:
        """Close the pty now, as if the cable were pulled."""
        self._disconnect_now = True
        self._wake()

    @property
    def connected(self) -> bool:
        """False once disconnected or closed."""
        return self.disconnected_t_ns is None and not self._closed

    @property
    def speed_commands(self) -> tuple[SpeedRecord, ...]:
        """Every speed command applied so far, oldest first."""
        with self._lock:
            return tuple(self._model.speed_log)

    @property
    def requests(self) -> int:
        """How many request lines arrived."""
        with self._lock:
            return self._stats.requests

    @property
    def fault_counts(self) -> dict[str, int]:
        """How many requests each fault kind hit."""
        with self._lock:
            return dict(self._stats.faults)

    @property
    def first_fault_t_ns(self) -> int | None:
        """When the first injected fault hit a request (``time.monotonic_ns``), or None."""
        with self._lock:
            return self._stats.first_fault_t_ns

    def true_pose_xyt(self) -> FloatArray:
        """The current true ``world_T_robot`` (x_m, y_m, theta_rad)."""
        with self._lock:
            self._catch_up()
            return self._model.pose_xyt.copy()

    def true_trajectory(self) -> Trajectory:
        """The true poses at every physics step, ``t_ns`` on the emulator clock."""
        with self._lock:
            return self._model.trajectory()

    def counters(self) -> tuple[int, int]:
        """The robot's (left, right) counters now."""
        with self._lock:
            self._catch_up()
            return self._model.counters()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the emulator stops serving (closed or disconnected).

        Joins in short slices, so that Ctrl-C reaches the caller (``emulate-koala``).

        Args:
            timeout_s: give up after this long (None: wait for ever), seconds.

        Returns:
            True when it stopped, False on timeout.
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while self._thread.is_alive():
            step = 0.2 if deadline is None else min(0.2, deadline - time.monotonic())
            if step <= 0:
                return False
            self._thread.join(step)
        return True

    def close(self) -> None:
        """Stop the thread and close the pty (idempotent)."""
        if self._closed:
            return
        self._stop.set()
        self._wake()
        self._thread.join(timeout=5.0)
        self._closed = True
        self._close_pty()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> KoalaEmulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # thread --------------------------------------------------------------------

    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")

    def _now_sim_ns(self) -> int:
        return time.monotonic_ns() - self._t0_ns

    def _catch_up(self) -> None:
        if not self._params.fast and self.connected:
            self._model.advance_to(self._now_sim_ns())

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._master = self._slave = -1

    def _do_disconnect(self) -> None:
        with self._lock:
            self._catch_up()
            self.disconnected_t_ns = time.monotonic_ns()
        log.info("emulator %s: disconnected", self.device_path)
        self._close_pty()

    def _run(self) -> None:
        buf = bytearray()
        tick = self._params.physics_dt_s
        while not self._stop.is_set():
            if self._disconnect_now:
                self._do_disconnect()
                return
            try:
                ready, _, _ = select.select([self._master, self._wake_r], [], [], tick)
            except (OSError, ValueError):
                return
            if self._wake_r in ready:
                with contextlib.suppress(OSError):
                    os.read(self._wake_r, 64)
                continue
            with self._lock:
                self._catch_up()
            if self._master not in ready:
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError:  # EIO: every slave descriptor closed
                data = b""
            if not data:
                time.sleep(tick)
                continue
            buf += data
            while True:
                cuts = [i for i in (buf.find(b"\r"), buf.find(b"\n")) if i >= 0]
                if not cuts:
                    break
                line = bytes(buf[: min(cuts)])
                del buf[: min(cuts) + 1]
                if line and not self._serve(line):
                    return

    def _serve(self, line: bytes) -> bool:
        """Handle one request line; False when the emulator disconnected."""
        letter = chr(line[0]).upper() if line[0] < 0x80 else "?"
        with self._lock:
            self._stats.requests += 1
            fault: Fault | None = None
            for armed in self._faults:
                if armed.matches(letter) and armed.hit() and fault is None:
                    fault = armed.fault
            self._faults = [a for a in self._faults if not a.spent]
            if fault is not None:
                self._stats.faults[fault.kind] = self._stats.faults.get(fault.kind, 0) + 1
                if self._stats.first_fault_t_ns is None:
                    self._stats.first_fault_t_ns = time.monotonic_ns()
            if fault is not None and fault.kind == "disconnect":
                pass
            elif fault is not None and fault.kind == "drop":
                log.info("emulator: dropped %r", line)
                return True
            else:
                if self._params.fast:
                    self._model.advance_to(
                        self._model.t_sim_ns + round(self._params.fast_step_s * 1e9)
                    )
                else:
                    self._catch_up()
                reply = self._model.handle_line(line)
        if fault is not None and fault.kind == "disconnect":
            self._do_disconnect()
            return False
        if fault is not None and fault.kind == "stall":
            log.info("emulator: no reply to %r (stall)", line)
            return True
        if fault is not None and fault.kind == "slow":
            if self._stop.wait(fault.delay_s):
                return False
        if fault is not None and fault.kind == "garble":
            name = _reply_name(self._model.dialect, letter)
            with self._lock:
                reply = _garble(self._rng, reply, name)
            log.info("emulator: garbled reply %r to %r", reply, line)
        try:
            os.write(self._master, reply)
        except OSError:
            return False
        return True


def _reply_name(dialect: Dialect, letter: str) -> CommandName | None:
    for name, ltr in LETTERS[dialect].items():
        if ltr == letter:
            return name
    return None


def _default_robot() -> RobotConfig:
    return load_scenario("office").robots[0]


def start_emulator(
    dialect: Dialect = "koala2.5",
    *,
    faults: Sequence[Fault] = (),
    seed: int = 0,
    params: EmulatorParams | None = None,
    robot: RobotConfig | None = None,
) -> KoalaEmulator:
    """Start an emulated Koala on a new pty; the caller closes it.

    This is what ``vslam-fg emulate-koala [--dialect koala2.5|classic]`` runs: print
    :meth:`KoalaEmulator.describe` (or ``device_path``), :meth:`KoalaEmulator.wait` until
    Ctrl-C, then :meth:`KoalaEmulator.close`.

    Args:
        dialect: ``koala2.5`` or ``classic``.
        faults: faults armed from the start.
        seed: seed of the slip and fault draws.
        params: clock mode and histories (default: wall clock).
        robot: wheel geometry, slip and start pose (default: the ``office`` scenario's robot).
            The encoder resolution is the robot's on a Koala 2.5, the classic nominal one
            otherwise.

    Returns:
        The running emulator.
    """
    if dialect not in NOMINAL:
        raise ConfigError(f"dialect must be koala2.5 or classic, got {dialect!r}")
    p = params or EmulatorParams()
    rb = robot or _default_robot()
    ppr = rb.wheels.ticks_per_rev if dialect == "koala2.5" and rb.wheels.ticks_per_rev else None
    units = KoalaParams(
        dialect=dialect,
        pulses_per_rev=ppr,
        wheel_radius_m=rb.wheels.wheel_radius_m,
        axle_length_m=rb.wheels.axle_length_m,
    ).units(dialect)
    rng_physics, rng_faults = np.random.default_rng(seed).spawn(2)
    model = KoalaRobotModel(
        dialect=dialect,
        units=units,
        wheels=units.wheels,
        noise=rb.wheel_noise,
        rng=rng_physics,
        start_pose_xyt=p.start_pose_xyt or rb.start_pose_xyt,
        counters0=p.counters0,
        physics_dt_s=p.physics_dt_s,
        max_records=p.max_records,
    )
    emu = KoalaEmulator(model, p, rng_faults, faults)
    log.info("%s", emu.describe())
    return emu


@contextlib.contextmanager
def run_emulator(
    dialect: Dialect = "koala2.5",
    *,
    faults: Sequence[Fault] = (),
    seed: int = 0,
    params: EmulatorParams | None = None,
    robot: RobotConfig | None = None,
) -> Iterator[KoalaEmulator]:
    """Run an emulated Koala for the duration of a ``with`` block (see :func:`start_emulator`).

    Yields:
        The running emulator; ``.device_path`` is the serial device to open.
    """
    emu = start_emulator(dialect, faults=faults, seed=seed, params=params, robot=robot)
    try:
        yield emu
    finally:
        emu.close()
