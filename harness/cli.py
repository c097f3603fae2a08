"""The harness's sub-commands of the ``companion`` CLI: ``demo`` and ``campaign``.

The product CLI (:mod:`companion.cli`) does not import the harness: it finds :func:`register`
through the ``slope_lander.commands`` entry point that the package metadata declares, so an
install without the harness has neither command. Registering only builds the parsers; the
handlers import the lockstep SITL, the campaign and Dask when the command runs, so ``companion fly``
and ``companion --help`` do not load them.
"""

from __future__ import annotations

import argparse
from typing import Any

from companion.cli import add_common_config, add_slope_source


def register(sub: Any) -> None:
    """Add ``demo`` and ``campaign`` to the ``companion`` sub-command parsers ``sub``."""
    _add_demo(sub)
    # the campaign parses its own argv (argparse's REMAINDER would not take leading options)
    cp = sub.add_parser("campaign", help="Monte Carlo landing campaign on the lockstep SITL", add_help=False)
    cp.add_argument("rest", nargs=argparse.REMAINDER)
    cp.set_defaults(argv_handler=_run_campaign)


def _add_demo(sub: Any) -> None:
    demo = sub.add_parser("demo", help="land on the built-in SITL in lockstep (the README's first command)")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--height", type=float, default=1.0, help="start height above the slope (m)")
    demo.add_argument("--start", choices=["hover", "ground"], default="hover",
                      help="hover: take over above the slope (the paper's t0); ground: arm, take off "
                           "and reposition above the landing point with PX4's modes first")
    demo.add_argument("--no-rc", action="store_true", help="disable the robust compensator")
    demo.add_argument("--no-lateral", action="store_true",
                      help="the paper's height+attitude-only controller (no horizontal position channels)")
    demo.add_argument("--compare", action="store_true", help="run with and without RC and compare")
    demo.add_argument("--mismatch", choices=["none", "paper"], default="none",
                      help="paper: true mass +20%%, inertia -15%%, thrust coefficient -10%%, 5 mm CoM offset "
                           "(relative to the --vehicle's airframe)")
    demo.add_argument("--wind", type=float, default=0.0, help="steady wind speed (m/s)")
    demo.add_argument("--gust", type=float, default=0.0, help="gust standard deviation (m/s)")
    demo.add_argument("--latency-ms", type=float, default=10.0, help="companion -> PX4 link latency")
    demo.add_argument("--telemetry-latency-ms", type=float, default=0.0,
                      help="PX4 -> companion link latency (ms; the SITL delays every byte it sends)")
    demo.add_argument("--vehicle", metavar="FILE|NAME",
                      help="the SITL's airframe from a vehicle file, or a shipped example's name (nominal, "
                           "sih_quadx, heavy_3kg, racer); the companion is told its spec-sheet values "
                           "(mass, inertia, arm, hover thrust, gear, rangefinder mount) under --config/--set")
    demo.add_argument("--json", action="store_true", help="print the figures as one JSON object on the last line")
    demo.add_argument("--campaign-run", metavar="SEED:INDEX",
                      help="replay run INDEX of `companion campaign --seed SEED` bit for bit")
    demo.add_argument("--envelope", metavar="FILE", help="with --campaign-run: the campaign's envelope file (or a shipped one's name: stress)")
    demo.add_argument("--seeds", type=int, metavar="N",
                      help="run N seeds (from --seed) per variant and print the mean of every figure "
                           "(|error| means for the signed touchdown errors); no log")
    demo.add_argument("--signing-key", metavar="FILE",
                      help="run the lockstep link MAVLink-2-signed with this key file (64 hex digits, mode 600)")
    add_slope_source(demo)
    add_common_config(demo)
    demo.set_defaults(handler=_run_demo)


def _run_demo(args: argparse.Namespace) -> int:
    from harness.demo import run_demo
    return run_demo(args)


def _run_campaign(argv: list[str]) -> int:
    from harness.campaign.cli import main_campaign
    return main_campaign(argv)
