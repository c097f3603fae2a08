"""Fixtures for the suite against a real PX4 SITL (SIH): one fresh PX4 instance per test.

PX4 is found through ``PX4_SITL_DIR`` (default: ``shared/px4-sitl`` beside the checkout); without
it every test here is skipped with one line saying why. PX4 runs in real time
(``PX4_SIM_SPEED_FACTOR=1``): the companion runs on the wall clock.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import px4sitl  # noqa: E402

#: parameters every instance starts with (PX4_PARAM_*): the offboard-loss action the companion's
#: preflight requires (Land, 0.5 s) and a take-off height inside the companion's start envelope
BASE_PARAMS: dict[str, float] = {"COM_OBL_RC_ACT": 4, "COM_OF_LOSS_T": 0.5, "MIS_TAKEOFF_ALT": 1.5}


@pytest.fixture(scope="session")
def px4_dir() -> Path:
    d, why = px4sitl.find_px4_dir()
    if d is None:
        pytest.skip(why)
    return d


@pytest.fixture(scope="session")
def px4_root(px4_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return px4sitl.runnable_root(px4_dir, tmp_path_factory.mktemp("px4root"))


def _start(px4_dir: Path, root: Path, base: Path, params: dict[str, float]) -> px4sitl.Px4:
    px4 = px4sitl.Px4(px4_dir, root, px4sitl.free_instance(), base, params=dict(params))
    px4.start()
    gcs = px4.gcs()
    try:
        gcs.wait_ready(30.0)
    except TimeoutError:
        px4.stop()
        raise AssertionError("PX4 did not come up:\n" + px4.output()[-3000:]) from None
    finally:
        gcs.close()
    return px4


@pytest.fixture
def px4(px4_dir: Path, px4_root: Path, tmp_path: Path) -> Iterator[px4sitl.Px4]:
    """A fresh PX4 instance with :data:`BASE_PARAMS`, heartbeat seen; stopped afterwards."""
    inst = _start(px4_dir, px4_root, tmp_path, BASE_PARAMS)
    try:
        yield inst
    finally:
        inst.stop()


@pytest.fixture
def px4_defaults(px4_dir: Path, px4_root: Path, tmp_path: Path) -> Iterator[px4sitl.Px4]:
    """A fresh PX4 instance with the airframe's own parameters only (for params check/apply)."""
    inst = _start(px4_dir, px4_root, tmp_path, {})
    try:
        yield inst
    finally:
        inst.stop()


def _start_sitl(base: Path, params: dict[str, float]):
    from autopilots import SitlAutopilot
    ap = SitlAutopilot(px4sitl.free_instance(), base, params=dict(params))
    ap.start()
    gcs = ap.gcs()
    try:
        gcs.wait_ready(30.0)
    except TimeoutError:
        ap.stop()
        raise AssertionError("our SITL did not come up:\n" + ap.output()[-3000:]) from None
    return ap


def _start_autopilot(request: pytest.FixtureRequest, base: Path):
    """Real PX4 (skipped with the reason when none is found) or our SITL, on a free instance, with
    :data:`BASE_PARAMS`."""
    if request.param == "px4":
        d = request.getfixturevalue("px4_dir")
        root = request.getfixturevalue("px4_root")
        ap = _start(d, root, base, BASE_PARAMS)
        ap.kind = "px4"
        ap.vehicle_config = px4sitl.SIH_VEHICLE
        ap.companion_args = ()
        return ap
    return _start_sitl(base, BASE_PARAMS)


@pytest.fixture(params=["sitl", "px4"])
def autopilot(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator:
    """The same scenario against our SITL and against real PX4 (one fresh instance per test):
    ``.kind`` says which, ``.vehicle_config`` is the companion's vehicle file for it, and
    :mod:`autopilots` reads each one's own record of the flight."""
    ap = _start_autopilot(request, tmp_path)
    try:
        yield ap
    finally:
        ap.stop()


@pytest.fixture(scope="module", params=["sitl", "px4"])
def shared_autopilot(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator:
    """One instance of each autopilot for a module's short checks that do not fly (boot state,
    stream rates, arming refusals): one PX4 boot instead of one per check."""
    ap = _start_autopilot(request, tmp_path_factory.mktemp(f"shared_{request.param}"))
    try:
        yield ap
    finally:
        ap.stop()
