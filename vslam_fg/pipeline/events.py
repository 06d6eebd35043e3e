"""Merge a robot's odometry and observation streams into one time-ordered event sequence.

An odometry step that spans an observation time is split there (constant-velocity arc; the
covariance is split in proportion to time), so that every observation is applied at the
pose of its own timestamp.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from vslam_fg.estimation.base import Observations, PixelObservations, RangeBearingObservations
from vslam_fg.models.odometry import OdometrySteps
from vslam_fg.records import FeatureStream, RangeBearingStream

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True, kw_only=True)
class OdometryEvent:
    """One body-frame arc from ``t0_ns`` to ``t1_ns`` with its 2x2 covariance."""

    t0_ns: int
    t1_ns: int
    ds_m: float
    dtheta_rad: float
    cov: FloatArray


@dataclass(frozen=True, kw_only=True)
class ImageFrame:
    """One camera image, not yet looked at (the images front end reads it).

    Only the time and the pixels reach the front end: no ids, no groundtruth. The pixels are
    in a file (a recording's image) or in memory (a live camera's grab, or the simulated
    camera's rendered view).

    Attributes:
        t_ns: image time.
        path: the image file (None: the image is ``pixels``).
        pixels: (H, W) uint8 grayscale image in memory (None: read ``path``).
        label: what error messages name when there is no file (e.g. ``rendered view``).
    """

    t_ns: int
    path: Path | None = None
    pixels: NDArray[np.uint8] | None = None
    label: str = "image"

    def __post_init__(self) -> None:
        if (self.path is None) == (self.pixels is None):
            raise ValueError("an image frame has either a file or pixels in memory")

    @property
    def where(self) -> str:
        """The file, or the label and time of an image in memory (for error messages)."""
        if self.path is not None:
            return str(self.path)
        return f"{self.label} at t={self.t_ns * 1e-9:.3f} s"


#: what a source gives the front end at an image time: observations, or a raw frame
Sighting = Observations | ImageFrame

#: what the estimator sees (after the front end)
Event = OdometryEvent | Observations

#: what a source gives the loop (before the front end)
SourceEvent = OdometryEvent | Sighting

S = TypeVar("S", bound=Sighting)


def _time_runs(t_ns: IntArray) -> tuple[IntArray, IntArray]:
    """Start and end indices of the runs of equal timestamps in a sorted stream."""
    n = t_ns.shape[0]
    cut = np.nonzero(np.diff(t_ns))[0] + 1
    starts = np.concatenate([[0], cut]).astype(np.int64) if n else np.zeros(0, np.int64)
    ends = np.concatenate([cut, [n]]).astype(np.int64) if n else np.zeros(0, np.int64)
    return starts, ends


def group_pixel_observations(features: FeatureStream) -> list[PixelObservations]:
    """Split a feature stream into one record per image time."""
    starts, ends = _time_runs(features.t_ns)
    return [
        PixelObservations(
            t_ns=int(features.t_ns[a]),
            track_id=features.track_id[a:b],
            uv_px=features.uv_px[a:b],
        )
        for a, b in zip(starts, ends, strict=True)
    ]


def group_range_bearing(stream: RangeBearingStream) -> list[RangeBearingObservations]:
    """Split a range-bearing stream into one record per timestamp."""
    starts, ends = _time_runs(stream.t_ns)
    return [
        RangeBearingObservations(
            t_ns=int(stream.t_ns[a]),
            landmark_id=stream.landmark_id[a:b],
            range_m=stream.range_m[a:b],
            bearing_rad=stream.bearing_rad[a:b],
        )
        for a, b in zip(starts, ends, strict=True)
    ]


def merge_events(steps: OdometrySteps, observations: Sequence[S]) -> Iterator[OdometryEvent | S]:
    """Yield odometry arcs and observations in time order, splitting arcs at observations.

    Observations before the first odometry time or after the last are applied at the
    nearest end (the pose is not extrapolated).
    """
    obs_t = np.array([o.t_ns for o in observations], dtype=np.int64)
    j = 0
    n_obs = len(observations)
    while j < n_obs and (len(steps) == 0 or obs_t[j] <= steps.t0_ns[0]):
        yield observations[j]
        j += 1
    for i in range(len(steps)):
        t0 = int(steps.t0_ns[i])
        t1 = int(steps.t1_ns[i])
        ds = float(steps.ds_m[i])
        dth = float(steps.dtheta_rad[i])
        cov = steps.cov[i]
        cur = t0
        while j < n_obs and obs_t[j] <= t1:
            t_obs = int(obs_t[j])
            if t_obs > cur and t1 > t0:
                frac = (t_obs - cur) / (t1 - t0)
                yield OdometryEvent(
                    t0_ns=cur, t1_ns=t_obs, ds_m=ds * frac, dtheta_rad=dth * frac, cov=cov * frac
                )
                cur = t_obs
            yield observations[j]
            j += 1
        if t1 > cur:
            frac = (t1 - cur) / (t1 - t0)
            yield OdometryEvent(
                t0_ns=cur, t1_ns=t1, ds_m=ds * frac, dtheta_rad=dth * frac, cov=cov * frac
            )
    while j < n_obs:
        yield observations[j]
        j += 1
