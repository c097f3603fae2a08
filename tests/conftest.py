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

Real-time flights (the ``flight`` marker and fixture, :class:`FlightPool`): a test names the
scenario that flies (``@pytest.mark.flight.with_args(scenario, **kw)``) and asserts on the record
the ``flight`` fixture hands it; tests naming the same scenario and arguments share one flight.
Consecutive flight tests may fly ``SLOPE_TEST_CONCURRENT_FLIGHTS`` at a time (default 1) while the
machine has CPU to spare (``SLOPE_TEST_FLIGHT_LOAD_LIMIT``), one companion at a time
(``companion_slot``, ``SLOPE_TEST_CONCURRENT_COMPANIONS``): the next flight's autopilot boots and
takes off while the current companion lands.
"""

from __future__ import annotations

import inspect
import os
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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


# ------------------------------------------------------------------ concurrent real-time flights
#: how many real-time flights (``flight`` marker) may be under way at the same time. Default 1:
#: one by one, as before. A flight is bound by the wall clock, not the CPU (one takeover against
#: PX4 or our SITL: ~0.35 of a core over its ~28 s, all its processes together, ``time pytest``),
#: so 2 lets the next flight boot its autopilot and take off while the current companion lands
#: (``companion_slot``). Measured on 2 cores loaded by other jobs, tests/px4 (23 tests): one by one
#: 567-587 s with 1-2 failing (load 7-11); 2 flights, one companion at a time 396-458 s with 11-13
#: failing (load 7-14: landing plans solved 1.5-1.9 s late, stale telemetry); 2 companions at once
#: 305-373 s with 9-11 failing (load 10-16). Not measured on a quiet machine: validate there
#: (``SLOPE_TEST_CONCURRENT_FLIGHTS=2``, 20 runs) before making it the default.
CONCURRENT_FLIGHTS_ENV = "SLOPE_TEST_CONCURRENT_FLIGHTS"
#: how many of them may run the companion (``companion fly`` / ``identify`` / ``params``: the
#: ``companion_slot`` fixture) at the same time (default 1)
CONCURRENT_COMPANIONS_ENV = "SLOPE_TEST_CONCURRENT_COMPANIONS"
#: with more than one flight allowed: a further flight starts beside a running one only while the
#: 1-min load average is below this (default: the number of CPUs); on a loaded machine the flights
#: go one by one (see the figures above)
FLIGHT_LOAD_LIMIT_ENV = "SLOPE_TEST_FLIGHT_LOAD_LIMIT"


def _env_number(name: str, default: float, integer: bool) -> float:
    raw = os.environ.get(name, "").strip()
    if not raw:
        return default
    try:
        v = int(raw) if integer else float(raw)
    except ValueError:
        v = 0
    if not v > 0:
        raise pytest.UsageError(f"{name}={raw!r}: expected a {'whole ' if integer else ''}number > 0")
    return v


@dataclass(frozen=True)
class _FlightKey:
    """One flight: its scenario function and its keyword arguments (sorted items). Tests whose
    marker and parameters give the same key share one flight."""
    scenario: Callable[..., Any]
    kwargs: tuple[tuple[str, Any], ...]


def _flight_keys(item: pytest.Item) -> list[_FlightKey]:
    """The flights of a test, in the order its ``@pytest.mark.flight.with_args(scenario, **kw)``
    marks are written (``with_args``: a mark given one function alone would decorate it). A
    scenario's arguments are ``kw`` plus those of the test's parameters (``callspec``) it takes by
    name."""
    params = getattr(item, "callspec", None)
    keys = []
    for m in reversed(list(item.iter_markers("flight"))):      # iter_markers: the last written first
        scenario = m.args[0]
        names = inspect.signature(scenario).parameters
        kw = {k: v for k, v in (params.params if params is not None else {}).items() if k in names}
        kw.update(m.kwargs)
        keys.append(_FlightKey(scenario, tuple(sorted(kw.items()))))
    return keys


class FlightPool:
    """Flies the scenarios of ``flight``-marked tests in threads, up to ``workers`` at a time (a
    further one only while the load average is below ``load_limit``; at most ``companions`` of them
    inside :attr:`companion_slot`), and hands each test its flight's record (or re-raises what the
    flight raised).

    When a test asks for its flight, that flight and every flight of the ``flight``-marked tests
    that follow it directly in the session (same directory, no other test in between) are started:
    only real-time flights overlap one another; nothing else runs beside them. A scenario takes
    ``tmp`` (a fresh directory), its keyword arguments, and may name session fixtures (resolved in
    the main thread when it is submitted)."""

    def __init__(self, tmp_factory: pytest.TempPathFactory, workers: int, companions: int,
                 load_limit: float) -> None:
        self._tmp = tmp_factory
        self._ex = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="flight")
        self._futures: dict[_FlightKey, Future] = {}
        self._load_limit = load_limit
        self._running = 0
        self._submitted = 0          # flights start in the order they were submitted (tickets)
        self._started = 0
        self._cv = threading.Condition()
        #: held by a scenario while its companion runs (``companion_slot`` fixture)
        self.companion_slot = threading.BoundedSemaphore(companions)

    def _fly(self, ticket: int, scenario: Callable[..., Any], kw: dict[str, Any]) -> Any:
        """Run one scenario, after every flight submitted before it has started; beside a running
        flight only while the machine has CPU to spare."""
        with self._cv:
            while self._started != ticket or (self._running > 0 and os.getloadavg()[0] >= self._load_limit):
                self._cv.wait(timeout=1.0)
            self._started += 1
            self._running += 1
            self._cv.notify_all()
        try:
            return scenario(**kw)
        finally:
            with self._cv:
                self._running -= 1
                self._cv.notify_all()

    def _submit(self, key: _FlightKey, request: pytest.FixtureRequest) -> None:
        names = inspect.signature(key.scenario).parameters
        kw = dict(key.kwargs)
        try:
            for n in names:
                if n not in kw and n != "tmp":
                    kw[n] = request.getfixturevalue(n)
            tmp = self._tmp.mktemp(key.scenario.__name__.strip("_"))
        except BaseException as exc:     # e.g. pytest.skip from a fixture: that flight's tests skip
            fut: Future = Future()
            fut.set_exception(exc)
            self._futures[key] = fut
            return
        self._futures[key] = self._ex.submit(self._fly, self._submitted, key.scenario, dict(kw, tmp=tmp))
        self._submitted += 1

    def record(self, request: pytest.FixtureRequest) -> Any:
        item = request.node
        keys = _flight_keys(item)
        if not keys:
            raise pytest.UsageError(f"{item.nodeid} asks for its flight but has no flight marker")
        if any(k not in self._futures for k in keys):
            items = item.session.items
            for it in items[items.index(item):]:
                ks = _flight_keys(it)
                if not ks or it.path.parent != item.path.parent:
                    break
                for k in ks:
                    if k not in self._futures:
                        self._submit(k, request)
        records = tuple(self._futures[k].result() for k in keys)
        return records[0] if len(records) == 1 else records

    def close(self) -> None:
        self._ex.shutdown(wait=True, cancel_futures=True)


@pytest.fixture(scope="session")
def _flight_pool(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FlightPool]:
    pool = FlightPool(tmp_path_factory, int(_env_number(CONCURRENT_FLIGHTS_ENV, 1, integer=True)),
                      int(_env_number(CONCURRENT_COMPANIONS_ENV, 1, integer=True)),
                      _env_number(FLIGHT_LOAD_LIMIT_ENV, float(os.cpu_count() or 1), integer=False))
    try:
        yield pool
    finally:
        pool.close()


@pytest.fixture(scope="session")
def companion_slot(_flight_pool: FlightPool) -> threading.BoundedSemaphore:
    """For a scenario (by name): ``with companion_slot:`` around the part where the companion runs,
    so that at most ``SLOPE_TEST_CONCURRENT_COMPANIONS`` (default 1) companions run at once while
    other flights boot their autopilots and take off."""
    return _flight_pool.companion_slot


@pytest.fixture
def flight(request: pytest.FixtureRequest, _flight_pool: FlightPool) -> Any:
    """The record of this test's flight (``@pytest.mark.flight.with_args(scenario, **kw)``), flown
    concurrently with the flights of the tests that follow (:class:`FlightPool`); a test with
    several flight marks gets their records as a tuple, in the order the marks are written."""
    return _flight_pool.record(request)
