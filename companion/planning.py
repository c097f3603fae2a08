"""Solving the landing plan away from the control loop.

The landing plan (reference, LQT sweeps, lateral plan) costs ~5 ms in the paper's mode and ~45 ms
with the lateral channels: ten 250 Hz periods. Solved in the control task it makes the loop miss
ticks; solved in a thread it still shares the GIL with the loop, which then waits for the
interpreter in slices. :class:`PlanWorker` solves it in a child process (``python -m
companion.planning``, at a lower priority) that owns its own copy of the controller's fixed models,
built from the same config, so the plan is bit for bit what :meth:`FlightCore.compute_plan` gives
(replay re-solves it inline and compares the setpoints).

Protocol on the child's stdin/stdout: frames of a 4-byte big-endian length and a pickle. First the
parent sends ``(AppConfig, rc_enabled, nice)`` and the child answers ``("ready", pid)``; then each
request (a :class:`companion.controller.pipeline.PlanRequest`) is answered with ``("ok", plan)``,
``("plan_error", type name, message)`` (infeasible: a ``ValueError``/``ArithmeticError`` inline too)
or ``("error", type name, message)`` (anything else). A few hundred kB per plan, well under a millisecond each way.
A plain subprocess and not :mod:`multiprocessing`: spawn re-imports the user's ``__main__``, and
fork copies a process that has live threads.
"""

from __future__ import annotations

import asyncio
import logging
import os
import pickle
import struct
import sys
from typing import Any, BinaryIO

from companion.config import AppConfig

log = logging.getLogger(__name__)

_LEN = struct.Struct(">I")
MAX_FRAME = 64 << 20


class PlanWorkerError(RuntimeError):
    """The worker process could not deliver a plan (not a planning failure)."""


def _frame(obj: Any) -> bytes:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    return _LEN.pack(len(data)) + data


def _write_frame(out: BinaryIO, obj: Any) -> None:
    out.write(_frame(obj))
    out.flush()


def _read_frame(inp: BinaryIO) -> Any:
    head = inp.read(4)
    if len(head) < 4:
        raise EOFError
    (n,) = _LEN.unpack(head)
    if n > MAX_FRAME:
        raise ValueError(f"frame of {n} bytes")
    data = inp.read(n)
    if len(data) < n:
        raise EOFError
    return pickle.loads(data)


def serve(inp: BinaryIO, out: BinaryIO) -> int:
    """The child's main loop (runs until its stdin closes)."""
    try:
        cfg, rc_enabled, nice = _read_frame(inp)
    except EOFError:
        return 0
    if nice:
        try:
            os.nice(nice)
        except OSError:   # pragma: no cover - not permitted here: run at normal priority
            pass
    from companion.core import FlightCore   # noqa: PLC0415 (heavy: numpy, scipy)
    controller = FlightCore(cfg, rc_enabled=rc_enabled).controller
    _write_frame(out, ("ready", os.getpid()))
    while True:
        try:
            req = _read_frame(inp)
        except EOFError:
            return 0
        try:
            _write_frame(out, ("ok", controller.compute_plan(req)))
        except (ValueError, ArithmeticError) as exc:    # the plan is infeasible (PlanError, ...)
            _write_frame(out, ("plan_error", type(exc).__name__, str(exc)))
        except Exception as exc:   # noqa: BLE001 - a bug or a resource problem: the parent solves inline
            _write_frame(out, ("error", type(exc).__name__, str(exc)))


class PlanWorker:
    """One child process that solves landing plans for a mission.

    :meth:`start` returns at once (the child imports numpy and builds the models meanwhile, ~1 s
    here, a few seconds on a Raspberry Pi). :meth:`solve` awaits one plan. A planning failure is
    raised as the controller's ``PlanError`` (a ``ValueError``); a failure of the worker itself
    (died, timed out, bad frame) as :class:`PlanWorkerError`, and the caller solves inline.
    """

    def __init__(self, cfg: AppConfig, rc_enabled: bool = True, nice: int = 10,
                 timeout_s: float = 10.0) -> None:
        self._init = (cfg, rc_enabled, nice)
        self.timeout_s = timeout_s
        self._proc: asyncio.subprocess.Process | None = None
        self._ready: asyncio.Task[None] | None = None
        self._lock = asyncio.Lock()

    async def start(self) -> None:
        if self._proc is not None:
            return
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")  # same bits, no extra threads
        self._proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "companion.planning", stdin=asyncio.subprocess.PIPE,
            stdout=asyncio.subprocess.PIPE, env=env)
        await self._send(self._init)
        self._ready = asyncio.create_task(self._handshake(), name="plan-worker-ready")

    async def _handshake(self) -> None:
        msg = await self._recv()
        if not (isinstance(msg, tuple) and msg and msg[0] == "ready"):
            raise PlanWorkerError(f"plan worker: unexpected hello {msg!r:.80}")

    async def _send(self, obj: Any) -> None:
        assert self._proc is not None and self._proc.stdin is not None
        self._proc.stdin.write(_frame(obj))
        await self._proc.stdin.drain()

    async def _recv(self) -> Any:
        assert self._proc is not None and self._proc.stdout is not None
        head = await self._proc.stdout.readexactly(4)
        (n,) = _LEN.unpack(head)
        if n > MAX_FRAME:
            raise PlanWorkerError(f"plan worker: frame of {n} bytes")
        return pickle.loads(await self._proc.stdout.readexactly(n))

    async def solve(self, req: Any) -> Any:
        from companion.controller.config import PlanError   # noqa: PLC0415
        async with self._lock:
            try:
                if self._proc is None:
                    await self.start()
                assert self._ready is not None
                await asyncio.wait_for(asyncio.shield(self._ready), self.timeout_s)
                await self._send(req)
                msg = await asyncio.wait_for(self._recv(), self.timeout_s)
            except PlanWorkerError:
                raise
            except (OSError, EOFError, asyncio.IncompleteReadError, asyncio.TimeoutError,
                    pickle.PickleError, AttributeError, TypeError) as exc:
                raise PlanWorkerError(f"plan worker failed: {type(exc).__name__}: {exc}") from exc
        if msg[0] == "ok":
            return msg[1]
        if msg[0] == "plan_error":
            raise PlanError(f"{msg[1]}: {msg[2]}")
        raise PlanWorkerError(f"plan worker: {msg[1]}: {msg[2]}")

    async def close(self) -> None:
        proc, self._proc = self._proc, None
        if self._ready is not None and not self._ready.done():
            self._ready.cancel()
        if proc is None:
            return
        try:
            if proc.stdin is not None:
                proc.stdin.close()
            await asyncio.wait_for(proc.wait(), 2.0)
        except (asyncio.TimeoutError, OSError, ProcessLookupError):
            try:
                proc.kill()
                await proc.wait()
            except ProcessLookupError:
                pass


def main() -> int:
    import signal
    # Ctrl-C goes to the whole process group: the parent decides; the child ends when its stdin
    # closes (the parent exited, however it exited)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    out = sys.stdout.buffer
    sys.stdout = sys.stderr     # nothing but frames on the pipe
    return serve(sys.stdin.buffer, out)


if __name__ == "__main__":
    sys.exit(main())
