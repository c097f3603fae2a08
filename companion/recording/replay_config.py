"""The configuration of a replay: the recorded one, or a what-if change of it.

:func:`build_config` rebuilds the :class:`~companion.config.AppConfig` from the log's
``config_json`` metadata, merges a TOML file and dotted overrides over it, and lists the keys that
changed (a what-if run when there are any).
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

from companion.errors import ConfigError
from companion.recording.errors import ReplayError
from companion.recording.log_reader import RecordedRun

__all__ = ["build_config"]


def _merge(dst: dict[str, Any], src: dict[str, Any]) -> None:
    for k, v in src.items():
        if isinstance(v, dict) and isinstance(dst.get(k), dict):
            _merge(dst[k], v)
        else:
            dst[k] = v


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: d}


def build_config(run: RecordedRun, overrides: dict[str, Any] | None = None,
                 config_file: str | Path | None = None) -> tuple[Any, bool, list[str]]:
    """``(AppConfig, rc_enabled, changed keys)`` for a replay of ``run``.

    The recorded ``config_json`` is the base; ``config_file`` (TOML) is merged over it (so a file
    with just ``[controller]`` changes is a what-if), then the dotted ``overrides``. The special
    override ``rc_enabled`` (true/false) switches the robust compensator.
    """
    from companion.config import AppConfig, from_dict, read_toml_file, set_dotted, to_dict
    meta = run.metadata.get("config_json")
    if meta is not None and "config" in meta:
        try:
            base = json.loads(meta["config"])
        except ValueError as exc:
            raise ReplayError(f"{run.path}: config_json metadata is not JSON ({exc})") from None
    elif config_file is not None:
        base = {}
    else:
        raise ReplayError(f"{run.path}: no config_json metadata in the log "
                          "(not recorded by companion fly/demo?); pass --config FILE")
    if base and "goaround" not in base:
        # recorded before go-arounds existed: that flight had none (a tracking fault aborted it)
        base["goaround"] = {"retries": 0}
    data = copy.deepcopy(base)
    if config_file is not None:
        _merge(data, read_toml_file(config_file))
    ov = dict(overrides or {})
    rec_rc = run.rc_enabled
    rc = True if rec_rc is None else rec_rc
    changed: list[str] = []
    if "rc_enabled" in ov:
        v = ov.pop("rc_enabled")
        if isinstance(v, str):
            v = v.strip().lower() in ("true", "1", "yes", "on")
        if not isinstance(v, bool):
            raise ConfigError(f"rc_enabled = {v!r}: expected true or false")
        if v != rc:
            changed.append("rc_enabled")
        rc = v
    for k, v in ov.items():
        set_dotted(data, k, v)
    cfg = from_dict(AppConfig, data)
    if not ov and config_file is None:
        return cfg, rc, changed          # the recorded configuration itself: nothing else changed
    try:
        base_flat = _flat(to_dict(from_dict(AppConfig, base))) if base else {}
    except ConfigError:
        base_flat = {}
    new_flat = _flat(to_dict(cfg))
    for k, v in new_flat.items():
        old = base_flat.get(k, _MISSING)
        same = old == v or (isinstance(v, float) and isinstance(old, float) and v != v and old != old)
        if not same:
            changed.append(k)
    return cfg, rc, changed


_MISSING = object()
