"""Where a log came from: the ``run`` metadata (versions, git revision, host) and the code digest.

:func:`code_digest` is the one fingerprint of source trees: the recorder stores the ``companion``
package's digest as ``source_sha256`` so that a replay that differs can tell "the code changed
since the recording" from "the run is not deterministic"; a campaign's envelope fingerprints its
landing code with it too.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import platform
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["code_digest", "source_digest", "collect_run_metadata"]

#: the ``companion`` package directory
_PACKAGE_DIR = Path(__file__).resolve().parents[1]


def code_digest(*package_dirs: Path) -> str:
    """SHA-256 (hex) over every ``*.py`` below the given package directories, in order: per file
    its path relative to the package's parent (``companion/core.py``), NUL, its bytes, NUL.
    An unreadable file is left out."""
    h = hashlib.sha256()
    for root in package_dirs:
        root = Path(root).resolve()
        for f in sorted(root.rglob("*.py")):
            try:
                data = f.read_bytes()
            except OSError:
                continue
            h.update(str(f.relative_to(root.parent)).encode() + b"\0" + data + b"\0")
    return h.hexdigest()


def source_digest() -> str:
    """:func:`code_digest` of the ``companion`` package (``source_sha256`` of the ``run`` metadata)."""
    return code_digest(_PACKAGE_DIR)


def _git_revision(pkg_dir: Path) -> tuple[str, str]:
    """(revision, dirty) of the checkout holding the package; ("unknown", "unknown") if none."""
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=pkg_dir, capture_output=True,
                             text=True, timeout=3.0)
        if rev.returncode != 0:
            return "unknown", "unknown"
        # --no-optional-locks: read-only, never refreshes .git/index under other people's feet
        st = subprocess.run(["git", "--no-optional-locks", "status", "--porcelain",
                             "--untracked-files=no"], cwd=pkg_dir, capture_output=True, text=True,
                            timeout=3.0)
        dirty = "unknown" if st.returncode != 0 else ("true" if st.stdout.strip() else "false")
        return rev.stdout.strip(), dirty
    except (OSError, subprocess.SubprocessError):
        return "unknown", "unknown"


def collect_run_metadata(extra: dict[str, Any] | None = None) -> dict[str, str]:
    """Metadata ``run``: start wall time, versions, git revision, host, plus ``extra`` (str()-ed)."""
    from importlib import metadata as im
    now = time.time_ns()
    out: dict[str, str] = {
        "start_wall_time_ns": str(now),
        "start_wall_time": _dt.datetime.fromtimestamp(now / 1e9, _dt.timezone.utc).isoformat(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "hostname": socket.gethostname(),
        "pid": str(os.getpid()),
        "argv": json.dumps(sys.argv),
    }
    for dist in ("slope-lander", "numpy", "scipy", "mcap", "pymavlink", "mavsdk", "matplotlib",
                 "zstandard", "lz4"):
        try:
            out[f"version_{dist}"] = im.version(dist)
        except im.PackageNotFoundError:
            pass
    rev, dirty = _git_revision(_PACKAGE_DIR)
    out["git_revision"] = rev
    out["git_dirty"] = dirty
    out["source_sha256"] = source_digest()
    for k, v in (extra or {}).items():
        out[str(k)] = v if isinstance(v, str) else json.dumps(v, default=str)
    return out
