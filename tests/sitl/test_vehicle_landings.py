"""``companion demo --vehicle NAME --json``: one lockstep landing on each shipped example vehicle.

The nominal file must fly bit for bit as without ``--vehicle``. The other airframes are flown with
the controller as it is (tuned for the nominal one), the companion told only their spec-sheet
values: what must hold there is that the SITL flies the file's airframe and that every run ends
either in a landing that stays within the SITL's own safe-contact bound or in a named failsafe
that hands the vehicle to PX4 -- not how precise it is (the README's table gives the figures).
"""

from __future__ import annotations

import json

import pytest

from companion.cli import main

NOT_FIGURES = ("wall_s", "rtf")   # wall-clock time: the only keys that differ between equal runs


def _demo(capsys, *argv: str) -> tuple[int, dict]:
    rc = main(["demo", "--json", *argv])
    out = capsys.readouterr().out.strip().splitlines()
    return rc, json.loads(out[-1])


@pytest.mark.parametrize("mismatch", ["none", "paper"])
def test_nominal_vehicle_file_flies_bit_for_bit_as_without_it(capsys, mismatch):
    rc0, plain = _demo(capsys, "--mismatch", mismatch)
    rc1, nominal = _demo(capsys, "--mismatch", mismatch, "--vehicle", "nominal")
    assert rc0 == rc1 == 0
    assert {k: v for k, v in plain.items() if k not in NOT_FIGURES} == \
        {k: v for k, v in nominal.items() if k not in NOT_FIGURES}


@pytest.mark.parametrize("name", ["sih_quadx", "heavy_3kg", "racer"])
def test_each_example_vehicle_lands_or_hands_over(capsys, name):
    rc, d = _demo(capsys, "--vehicle", name)
    assert rc in (0, 1) and d["sim_s"] > 3.0
    if rc == 0:
        assert d["mission_ok"] is True and d["touchdown_time_s"] is not None
        assert d["normal_speed_mps"] < 1.0     # the SITL's own safe-contact bound (sitl.plant landed_ok)
    else:
        assert d["mission_ok"] is False and d["mission_reason"]
