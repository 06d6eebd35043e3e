"""A known-landmark file (``id,x_m,y_m,z_m``): surveyed positions, world frame, metres.

The same CSV as a dataset's ``landmarks.csv`` (``docs/dataset-format.md``), on its own: the
input of ``vslam-fg calibrate extrinsic --landmarks``. :func:`read_landmarks` and
:func:`write_landmarks` are a pair; a round trip is exact (floats are written with ``repr``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from vslam_fg.errors import FormatError
from vslam_fg.files import require_regular_file
from vslam_fg.io.csvutil import read_csv, write_csv
from vslam_fg.io.dataset_checks import check_landmarks, csv_lines
from vslam_fg.io.dataset_format import DEFAULT_LIMITS, LANDMARKS_HEADER, FormatLimits
from vslam_fg.records import Landmarks


def read_landmarks(
    path: str | os.PathLike[str], *, limits: FormatLimits = DEFAULT_LIMITS
) -> Landmarks:
    """Read a known-landmark CSV.

    Raises:
        FormatError: naming the file and the line: a missing or non-regular file, a wrong
            header, a non-number, a repeated or negative id, a position beyond the limits,
            or no landmark at all.
    """
    p = require_regular_file(Path(path))
    lid, x, y, z = read_csv(p, LANDMARKS_HEADER, ("int", "float", "float", "float"))
    ids = np.asarray(lid, dtype=np.int64)
    xyz = np.stack([np.asarray(c, dtype=np.float64) for c in (x, y, z)], axis=-1).reshape(-1, 3)
    if ids.shape[0] == 0:
        raise FormatError(p, "no landmarks (expected one row per landmark after the header)")
    check_landmarks(p, ids, xyz, csv_lines(ids.shape[0]), limits)
    return Landmarks(id=ids, xyz_m=xyz)


def write_landmarks(path: str | os.PathLike[str], landmarks: Landmarks) -> Path:
    """Write a known-landmark CSV atomically; return its path."""
    p = Path(path)
    xyz = np.asarray(landmarks.xyz_m, dtype=np.float64).reshape(-1, 3)
    write_csv(
        p,
        LANDMARKS_HEADER,
        ("int", "float", "float", "float"),
        (np.asarray(landmarks.id, dtype=np.int64), xyz[:, 0], xyz[:, 1], xyz[:, 2]),
    )
    return p
