"""Fixtures of the CLI tests: the sample ROS bags of ``tests/io/bag_samples.py``."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path


def _register(name: str, path: Path) -> None:
    """Make a test helper module importable as ``name`` (pytest runs in importlib mode)."""
    if name in sys.modules:
        return
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)


_register("bag_samples", Path(__file__).parents[1] / "io" / "bag_samples.py")
