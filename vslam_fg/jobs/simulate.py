"""The simulate job behind ``vslam-fg simulate`` (and the demo's first stage)."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Literal

from vslam_fg.jobs.common import ProgressFactory, no_progress
from vslam_fg.records import Dataset
from vslam_fg.sim.scenario import Scenario


def simulate_and_write(
    scenario: Scenario,
    seed: int | None,
    images_every: int | None,
    out: Path,
    *,
    bars: ProgressFactory = no_progress,
    driver: Literal["explore", "waypoint"] | None = None,
    force: bool = False,
) -> tuple[Dataset, Path]:
    """Simulate, render the listed images (if any, during the drive) and write the dataset folder.

    Args:
        scenario: the scenario.
        seed: seed of the simulation (None: the scenario's).
        images_every: render every k-th camera frame (None: the scenario's setting).
        out: dataset folder (a new one; an existing dataset only with ``force``).
        bars: progress-bar factory.
        driver: how the route is driven (None: the scenario's setting; see
            :func:`vslam_fg.sim.simulator.simulate`).
        force: replace an existing dataset at ``out``.

    Returns:
        The dataset and the folder written.
    """
    from vslam_fg.io.dataset import check_dataset_output, write_dataset
    from vslam_fg.sim.simulator import simulate as run_sim

    check_dataset_output(out, overwrite=force)
    with tempfile.TemporaryDirectory(prefix="vslam-fg-images-") as tmp:
        # the listed images are rendered in worker processes while the robots drive
        with bars(f"simulate {scenario.name}") as bar:
            dataset = run_sim(
                scenario,
                seed=seed,
                progress=bar,
                images_every=images_every,
                driver=driver,
                render_to=tmp,
            )
        if not any(r.images is not None for r in dataset.robots.values()):
            return dataset, write_dataset(dataset, out, overwrite=force)
        return dataset, write_dataset(dataset, out, overwrite=force, image_root=tmp)
