"""Markers by kind of test, from where the test lives (``pytest -m unit``, ``-m "not slow"``, ...).

* ``realtime``: the test is marked so (UDP in real time, wall-clock timing) or its module's name
  says so; these are also the ones most sensitive to a loaded machine.
* ``integration``: the companion flies the SITL (lockstep, the CLI, a subprocess) or the SITL
  talks to a client over sockets: the top-level ``tests/test_*.py``, ``tests/security/``, and the
  modules of :data:`INTEGRATION_MODULES`.
* ``unit``: everything else (one module or package in isolation: controller math, codec, config,
  the plant, the MAVLink wire format, ...).

Exactly one of the three per test. ``slow`` stays as the modules set it: the fast lane
``pytest -m "not slow"`` skips the long closed-loop and real-time tests.
"""

from __future__ import annotations

from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent

#: Modules outside ``tests/security/`` and the top level that fly or serve the SITL (some of
#: their tests may be smaller; the module's main subject decides).
INTEGRATION_MODULES = frozenset({
    "companion/test_campaign.py", "companion/test_demo_cli.py", "companion/test_identify_sitl.py", "companion/test_mission_sitl.py",
    "companion/test_planning.py", "companion/test_px4params.py", "companion/test_replay.py",
    "companion/test_recording.py", "controller/test_ctrl_sitl_loop.py",
    "sitl/test_mavsdk_client.py", "sitl/test_pymavlink_client.py", "sitl/test_vehicle_landings.py",
})

KINDS = ("unit", "integration", "realtime")


def kind_of(rel: str, marked_realtime: bool) -> str:
    """The kind of a test in ``rel`` (its file, relative to ``tests/``, with ``/``)."""
    if marked_realtime or "realtime" in Path(rel).name:
        return "realtime"
    if "/" not in rel or rel.startswith("security/") or rel in INTEGRATION_MODULES:
        return "integration"
    return "unit"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        try:
            rel = Path(str(item.path)).resolve().relative_to(TESTS).as_posix()
        except ValueError:          # collected from outside tests/
            continue
        kind = kind_of(rel, item.get_closest_marker("realtime") is not None)
        if item.get_closest_marker(kind) is None:
            item.add_marker(getattr(pytest.mark, kind))
