"""Fixtures for the suite against a real PX4 SITL (SIH): one fresh PX4 instance per test or flight.

PX4 is found through ``PX4_SITL_DIR`` (default: ``shared/px4-sitl`` beside the checkout); without
it every test here that needs PX4 is skipped with one line saying why. PX4 runs in real time
(``PX4_SIM_SPEED_FACTOR=1``): the companion runs on the wall clock. The flights (``flight``
marker, ``tests/conftest.py``) start their autopilots themselves (:func:`autopilots.start`), a few
at a time in threads.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import autopilots  # noqa: E402
import px4sitl  # noqa: E402
from autopilots import BASE_PARAMS, Px4Build  # noqa: E402,F401


@pytest.fixture(scope="session")
def px4_build(tmp_path_factory: pytest.TempPathFactory) -> Px4Build:
    """The PX4 build, or why there is none (a flight against our SITL needs none)."""
    d, why = px4sitl.find_px4_dir()
    if d is None:
        return Px4Build(None, None, why)
    return Px4Build(d, px4sitl.runnable_root(d, tmp_path_factory.mktemp("px4root")))


@pytest.fixture(scope="session")
def px4_dir(px4_build: Px4Build) -> Path:
    if px4_build.dir is None:
        pytest.skip(px4_build.why)
    return px4_build.dir


@pytest.fixture(scope="session")
def px4_root(px4_build: Px4Build, px4_dir: Path) -> Path:
    assert px4_build.root is not None
    return px4_build.root


@pytest.fixture
def px4(px4_build: Px4Build, tmp_path: Path) -> Iterator[px4sitl.Px4]:
    """A fresh PX4 instance with :data:`BASE_PARAMS`, heartbeat seen; stopped afterwards."""
    inst = autopilots.start_px4(px4_build, tmp_path, BASE_PARAMS)
    try:
        yield inst
    finally:
        inst.stop()


@pytest.fixture
def px4_defaults(px4_build: Px4Build, tmp_path: Path) -> Iterator[px4sitl.Px4]:
    """A fresh PX4 instance with the airframe's own parameters only (for params check/apply)."""
    inst = autopilots.start_px4(px4_build, tmp_path, {})
    try:
        yield inst
    finally:
        inst.stop()


@pytest.fixture(params=["sitl", "px4"])
def autopilot(request: pytest.FixtureRequest, px4_build: Px4Build, tmp_path: Path) -> Iterator:
    """The same scenario against our SITL and against real PX4 (one fresh instance per test):
    ``.kind`` says which, ``.vehicle_config`` is the companion's vehicle file for it, and
    :mod:`autopilots` reads each one's own record of the flight. (The flights of
    ``test_px4_sitl.py`` take ``autopilot`` as a parameter and start it in :mod:`flights`.)"""
    ap = autopilots.start(request.param, tmp_path, px4_build)
    try:
        yield ap
    finally:
        ap.stop()


@pytest.fixture(scope="module", params=["sitl", "px4"])
def shared_autopilot(request: pytest.FixtureRequest, px4_build: Px4Build,
                     tmp_path_factory: pytest.TempPathFactory) -> Iterator:
    """One instance of each autopilot for a module's short checks that do not fly (boot state,
    stream rates, arming refusals): one PX4 boot instead of one per check."""
    ap = autopilots.start(request.param, tmp_path_factory.mktemp(f"shared_{request.param}"), px4_build)
    try:
        yield ap
    finally:
        ap.stop()
