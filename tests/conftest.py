"""Fixtures shared across the test folders (they mirror the packages: hal, control, perception, planning,
recording, service = the top-level rus_service modules, sim = sim_backend). Helpers shared by several test
files live in tests/support/ (on the path through `pythonpath` in pyproject.toml)."""

import pytest

from rus_service.control.robot_model import RobotModel


def pytest_collection_modifyitems(config, items):
    """The tests marked `long` first (stable otherwise): xdist hands the first tests out one per worker, so
    each long one starts at once and the other worker runs the short ones beside it, instead of a long test
    collected late holding the suite's end."""
    items.sort(key=lambda item: item.get_closest_marker("long") is None)


@pytest.fixture(scope="session")
def indenter_model() -> RobotModel:
    """The iiwa 7 with the indenter (the project's URDF), for tests that only read kinematics and dynamics."""
    return RobotModel("indenter")
