"""Real nuScenes v1.0-mini val ground truth for the evaluation tests (tests/helpers/nuscenes_gt.py builds it)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers import nuscenes_gt


@pytest.fixture(scope="session")
def mini_val_future(shared_data: Path) -> dict:
  """sample_token -> {"waypoints" [6, 2] lidar axes, "valid" [6], "agent_boxes": 6 arrays [m, 5]} (81 keyframes)."""
  return nuscenes_gt.mini_val_future(shared_data)


@pytest.fixture(scope="session")
def agent_driver_predictions(shared_data: Path) -> dict:
  """Agent-Driver's predicted trajectories, sample_token -> float [6, 2] lidar axes (6,019 val tokens)."""
  return nuscenes_gt.agent_driver_predictions(shared_data)
