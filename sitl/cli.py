"""sitl: a PX4-like quadrotor SITL (plant + autopilot) on PX4 SITL's UDP ports (or a serial device).

The Onboard/API link sends from UDP 14580 to 127.0.0.1:14540 (MAVSDK ``udpin://0.0.0.0:14540``,
pymavlink ``udpin:0.0.0.0:14540``), the GCS link from 18570 to 127.0.0.1:14550; both answer whoever
talks to them. Runs until SIGINT/SIGTERM (a second SIGINT forces) or --duration sim seconds.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import os
import signal
import sys
from typing import Any

__all__ = ["main", "build_parser", "write_result"]

log = logging.getLogger("sitl")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="sitl", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_argument_group("scenario")
    g.add_argument("--slope-roll-deg", type=float, default=0.0, help="slope roll angle (deg)")
    g.add_argument("--slope-pitch-deg", type=float, default=0.0, help="slope pitch angle (deg)")
    g.add_argument("--relief", choices=("none", "step", "ridge", "bump"), default="none",
                   help="non-planar patch (issue 18: surfaces to refuse), see sitl.world")
    g.add_argument("--relief-height", type=float, default=0.0, metavar="M",
                   help="step / ridge / bump height above the plane (m)")
    g.add_argument("--relief-offset", type=float, default=0.0, metavar="M",
                   help="edge / ridge line / bump centre from the landing point along the azimuth (m)")
    g.add_argument("--relief-azimuth-deg", type=float, default=90.0,
                   help="direction across the edge / ridge, deg from north towards east")
    g.add_argument("--relief-width", type=float, default=0.3, metavar="M",
                   help="ridge half-width / bump radius (m)")
    g.add_argument("--roughness", type=float, default=0.0, metavar="M",
                   help="sinusoidal roughness amplitude on the patch (m)")
    g.add_argument("--roughness-wavelength", type=float, default=0.2, metavar="M",
                   help="roughness wavelength (m)")
    g.add_argument("--rangefinder", action="append", default=[], metavar="ID:X,Y,Z[:DX,DY,DZ]",
                   help="an extra downward rangefinder (repeatable; issue 18): DISTANCE_SENSOR id 1..255, "
                        "mount in body FRD from the geometric centre (m), look direction in body FRD "
                        "(default 0,0,1 = straight down); the vehicle's own stays id 0")
    g.add_argument("--range-dropout", type=float, default=0.0, metavar="P",
                   help="probability of an invalid reading (quality 0), every rangefinder")
    g.add_argument("--range-out-of-range", type=float, default=0.0, metavar="P",
                   help="probability of a reading at the sensor's max distance")
    g.add_argument("--range-outliers", type=float, default=0.0, metavar="P",
                   help="probability of a short reading (uniform between min distance and the truth)")
    g.add_argument("--height", type=float, default=1.0,
                   help="start height of the CoM above the surface for --start hover (m)")
    g.add_argument("--start", choices=("ground", "hover", "slope"), default="hover",
                   help="hover: armed in Hold above the landing point; ground: disarmed next to it")
    g.add_argument("--seed", type=int, default=0, help="random seed (disturbances, sensor noise)")
    g.add_argument("--mismatch", choices=("none", "paper"), default="none",
                   help="true plant differs from the nominal one (the --vehicle's) as in the paper")
    g.add_argument("--wind", type=float, default=0.0, help="steady wind, north component (m/s)")
    g.add_argument("--wind-east", type=float, default=0.0, help="steady wind, east component (m/s)")
    g.add_argument("--gust", type=float, default=0.0, help="gust std per axis (m/s)")
    g.add_argument("--latency-ms", type=float, default=0.0,
                   help="companion -> autopilot link latency (ms)")
    g.add_argument("--telemetry-latency-ms", type=float, default=0.0,
                   help="autopilot -> companion latency of the Onboard/API link (ms)")
    g.add_argument("--vehicle", metavar="FILE|NAME",
                   help="vehicle file (TOML: mass, inertia, rotors, gear, rangefinder, PX4 parameters) or "
                        "the name of a shipped example (nominal, sih_quadx, heavy_3kg, racer); default: "
                        "the paper's airframe. Its [px4] parameters apply after --params, before --param")
    g.add_argument("--params", metavar="FILE", help="QGC/PX4 .params file to load at start")
    g.add_argument("--param", metavar="NAME=VALUE", action="append", default=[],
                   help="set one parameter (repeatable; applied after --params)")
    r = ap.add_argument_group("run")
    r.add_argument("--speed", type=float, default=1.0, help="sim seconds per wall second")
    r.add_argument("--duration", type=float, default=None, help="stop after this many sim seconds")
    r.add_argument("--result", metavar="FILE",
                   help="JSON result (landing + mode/arm state), written at the first touchdown "
                        "and again on exit")
    r.add_argument("--log-level", default="INFO",
                   choices=("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"))
    n = ap.add_argument_group("network")
    n.add_argument("--instance", type=int, default=0, help="PX4 SITL instance: adds i to all ports")
    n.add_argument("--bind", default="127.0.0.1", help="local address to bind")
    n.add_argument("--remote-host", default="127.0.0.1", help="initial peer host")
    n.add_argument("--offboard-port", type=int, default=14540, help="remote port of the API link")
    n.add_argument("--offboard-local-port", type=int, default=14580, help="local port of the API link")
    n.add_argument("--gcs-port", type=int, default=14550, help="remote port of the GCS link")
    n.add_argument("--gcs-local-port", type=int, default=18570, help="local port of the GCS link")
    n.add_argument("--no-gcs", action="store_true", help="no GCS link")
    n.add_argument("--serial", metavar="PATH[:BAUD]",
                   help="serve the Onboard/API link on this serial device instead of UDP (baud "
                        "default 921600); 'pty[:BAUD]' creates a pty pair and prints the companion's "
                        "end ('serial: /dev/pts/N'). Bytes are paced at the baud rate (10 bits a byte)")
    n.add_argument("--serial-mav-rate", type=float, default=0.0, metavar="B/S",
                   help="PX4 MAV_x_RATE of the serial link, bytes/s (0: baud/20, as PX4)")
    n.add_argument("--serial-ber", type=float, default=0.0, metavar="RATE",
                   help="bit error rate of the serial line, both directions (e.g. 1e-5)")
    n.add_argument("--serial-txbuf", type=int, default=3000, metavar="BYTES",
                   help="UART TX buffer: a frame that does not fit is dropped, as PX4 does")
    s = ap.add_argument_group("MAVLink signing (PX4 MAV_SIGN_CFG)")
    s.add_argument("--signing-key", metavar="FILE",
                   help="32-byte secret as 64 hex digits (file mode 600): sign every frame and drop "
                        "unsigned, wrongly signed or replayed input (except RADIO_STATUS, ADSB_VEHICLE, "
                        "COLLISION, as PX4 does)")
    s.add_argument("--allow-unsigned", action="store_true",
                   help="with --signing-key: still sign, but accept unsigned input (MAV_SIGN_CFG 0)")
    return ap


def _parse_param(text: str) -> tuple[str, int | float]:
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise ValueError(f"--param: expected NAME=VALUE, got {text!r}")
    try:
        return name.strip(), int(value)
    except ValueError:
        return name.strip(), float(value)


def _jsonable(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if hasattr(x, "item") and callable(x.item):  # numpy scalar
        return _jsonable(x.item())
    return x


def write_result(path: str, sim, extra: dict[str, Any] | None = None) -> None:
    """Write ``sim.result()`` (plus ``extra`` keys) as JSON (NaN -> null), atomically (temp file +
    rename)."""
    data = _jsonable({**sim.result(), **(extra or {})})
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(data, fh, indent=2, sort_keys=True)
        fh.write("\n")
    os.replace(tmp, path)


def parse_rangefinder(text: str):
    """``ID:X,Y,Z[:DX,DY,DZ]`` -> :class:`sitl.sensors.RangefinderMount` (ValueError names the option)."""
    from sitl.sensors import RangefinderMount

    parts = text.split(":")
    try:
        if len(parts) not in (2, 3):
            raise ValueError("expected 2 or 3 ':'-separated fields")
        pos = tuple(float(v) for v in parts[1].split(","))
        d = tuple(float(v) for v in parts[2].split(",")) if len(parts) == 3 else (0.0, 0.0, 1.0)
        return RangefinderMount(pos, d, int(parts[0]))
    except ValueError as exc:
        raise ValueError(f"--rangefinder: expected ID:X,Y,Z[:DX,DY,DZ], got {text!r} ({exc})") from exc


def _make_sim(args):
    from sitl.plant import PlantConfig
    from sitl.sensors import RangeFaults
    from sitl.sim import SimConfig, Simulation
    from sitl.vehicle import mismatch_paper, paper_vehicle
    from sitl.vehicle_file import load_vehicle

    vfile = load_vehicle(args.vehicle) if args.vehicle else None   # ValueError names file and key
    nominal = vfile.vehicle if vfile is not None else paper_vehicle()
    pc = PlantConfig(nominal=nominal, true=mismatch_paper(nominal) if args.mismatch == "paper" else None,
                     slope_roll_deg=args.slope_roll_deg, slope_pitch_deg=args.slope_pitch_deg,
                     relief_kind=args.relief, relief_height_m=args.relief_height,
                     relief_offset_m=args.relief_offset, relief_azimuth_deg=args.relief_azimuth_deg,
                     relief_width_m=args.relief_width, roughness_amplitude_m=args.roughness,
                     roughness_wavelength_m=args.roughness_wavelength,
                     extra_rangefinders=tuple(parse_rangefinder(t) for t in args.rangefinder),
                     range_faults=RangeFaults(args.range_dropout, args.range_out_of_range, args.range_outliers),
                     start=args.start, start_height_m=args.height,
                     wind_ned_m_s=(args.wind, args.wind_east, 0.0), gust_std_m_s=args.gust)
    overrides = dict(vfile.px4_params) if vfile is not None else {}
    overrides.update(_parse_param(p) for p in args.param)
    key = None
    if args.signing_key:
        from mavcommon.signing import load_key_file
        key = load_key_file(args.signing_key)   # SigningKeyError (a ValueError) names the fix
    elif args.allow_unsigned:
        raise ValueError("--allow-unsigned needs --signing-key")
    return Simulation(SimConfig(plant=pc, seed=args.seed, latency_ms=args.latency_ms,
                                telemetry_latency_ms=args.telemetry_latency_ms, params_file=args.params,
                                param_overrides=overrides,
                                signing_key=key, signing_require=not args.allow_unsigned,
                                signing_clock="wall"))


def _serial_spec(args):
    """The --serial* options as a SerialSpec, or None without --serial (ValueError if malformed)."""
    if not args.serial:
        return None
    from sitl.serial_link import parse_serial_spec

    if not 0.0 <= args.serial_ber < 0.5:
        raise ValueError(f"--serial-ber {args.serial_ber}: expected 0 <= rate < 0.5")
    if args.serial_txbuf < 300:
        raise ValueError(f"--serial-txbuf {args.serial_txbuf}: expected >= 300 bytes (one frame)")
    return parse_serial_spec(args.serial, mav_rate_bytes_s=args.serial_mav_rate, ber=args.serial_ber,
                             tx_buffer_bytes=args.serial_txbuf, seed=args.seed)


async def _serve(sim, args, serial_out: dict[str, Any]) -> None:
    from sitl.udp import LinkSpec, UdpServer

    i = args.instance
    spec = _serial_spec(args)
    links = [] if spec else [LinkSpec("default", args.offboard_local_port + i, args.offboard_port + i,
                                      "onboard")]
    if not args.no_gcs:
        links.append(LinkSpec("gcs", args.gcs_local_port + i, args.gcs_port + i, "normal"))
    server = UdpServer(sim, links, bind_host=args.bind, remote_host=args.remote_host,
                       speed=args.speed)
    loop = asyncio.get_running_loop()
    main_task = asyncio.current_task()
    signals_seen = 0

    def on_signal(signame: str) -> None:
        nonlocal signals_seen
        signals_seen += 1
        if signals_seen == 1:
            log.info("%s: stopping", signame)
            server.stop()
        elif main_task is not None:
            log.warning("%s again: forcing exit", signame)
            main_task.cancel()

    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, on_signal, sig.name)
        except (NotImplementedError, RuntimeError):  # not the main thread / platform
            pass
    serial = None
    try:
        async with server:
            if spec is not None:
                from sitl.serial_link import SerialLink

                serial = SerialLink(spec, sim.ports["default"])
                print(f"serial: {serial.open(loop)}", flush=True)
                server.after_steps.append(serial.pump)
                serial_out["link"] = serial
            log.info("sitl running (speed %.3g, start %s)", args.speed, args.start)
            await server.run(duration_s=args.duration)
    finally:
        if serial is not None:
            serial.close()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.remove_signal_handler(sig)
            except (NotImplementedError, RuntimeError, ValueError):
                pass


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        sim = _make_sim(args)
    except (ValueError, OSError) as exc:
        print(f"sitl: {exc}", file=sys.stderr)
        return 2
    serial_out: dict[str, Any] = {}

    def extra() -> dict[str, Any]:
        link = serial_out.get("link")
        return {"serial": link.stats()} if link is not None else {}
    if args.result:
        sim.on_touchdown(lambda s: write_result(args.result, s, extra()))
    code = 0
    try:
        asyncio.run(_serve(sim, args, serial_out))
    except ValueError as exc:
        print(f"sitl: {exc}", file=sys.stderr)
        code = 2
    except OSError as exc:
        print(f"sitl: cannot open the links: {exc}", file=sys.stderr)
        code = 1
    except (KeyboardInterrupt, asyncio.CancelledError):
        code = 130
    finally:
        if args.result:
            try:
                write_result(args.result, sim, extra())
            except OSError as exc:
                print(f"sitl: cannot write {args.result}: {exc}", file=sys.stderr)
                code = code or 1
    res = sim.result()
    print(f"sitl: t={sim.t_s:.2f} s mode={res['mode']} armed={res['armed']} "
          f"landed_state={res['landed_state_name']} landed_ok={res['landed_ok']}")
    if serial_out.get("link") is not None:
        print(f"sitl: serial {json.dumps(serial_out['link'].stats(), sort_keys=True)}")
    return code
