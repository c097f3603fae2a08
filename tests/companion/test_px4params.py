"""``.params`` files, byte-wise parameter encoding, the shipped firmware_params, and params check/apply.

The check / apply / preflight tests run against :class:`FakeVehicle`, a small in-test object that
implements only ``param_read`` / ``param_set`` and stores values the way PX4 does (the float32 that
arrives is reinterpreted with the *vehicle's* type). The real-link tests come with the link: the
``test_params_tool_sitl_e2e_*`` tests at the end apply and check the shipped file on the in-process
SITL (``sitl.sim``) through ``companion.link.factory.open_link`` over real MAVLink bytes, in
lockstep (skipped if either module is missing).
"""

from __future__ import annotations

import asyncio
import math
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import firmware_params
from companion.errors import ConfigError, LinkError, LinkTimeout
from companion.params_tool import (PX4_DEFAULT_RATE_GAINS, RATE_GAIN_NAMES, SAFETY_REQUIREMENTS,
                                   ParamDiff, apply_params, check_params, expected_for_preflight,
                                   expected_requirements, format_apply_summary, format_diff_table,
                                   is_reboot_required, preflight_param_check)
from companion.px4params import (MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32, PARAM_TYPE_NAMES,
                                 ParamEntry, ParamFileError, decode_param_float, encode_param_float,
                                 format_params, load_params_files, parse_params_file,
                                 parse_params_text)

FIRMWARE = firmware_params.directory()
COMPONENT_FILES = ("companion_link.params", "offboard_failsafe.params", "rangefinder_height.params",
                   "land_detector.params", "rate_gains_paper_quad.params")
ALL_FILE = "slope_lander_all.params"
MAIN_FILE = "companion_link_px4_main.params"

FUZZ = settings(database=None, deadline=None, max_examples=300,
                suppress_health_check=[HealthCheck.too_slow])

EXAMPLE = """# Onboard parameters for Vehicle 1
#
# Vehicle-Id Component-Id Name Value Type
1\t1\tCOM_OF_LOSS_T\t0.5\t9
1\t1\tMAV_1_CONFIG\t102\t6
"""


def _key(e: ParamEntry):
    return (e.sysid, e.compid, e.name, e.value, e.type)


def _f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


# --------------------------------------------------------------------------- parser


def test_parse_params_text_reads_the_qgc_example():
    entries = parse_params_text(EXAMPLE, "ex.params")
    assert [_key(e) for e in entries] == [(1, 1, "COM_OF_LOSS_T", 0.5, 9),
                                          (1, 1, "MAV_1_CONFIG", 102, 6)]
    assert [e.line for e in entries] == [4, 5]
    assert all(e.source == "ex.params" for e in entries)
    assert isinstance(entries[0].value, float) and isinstance(entries[1].value, int)


def test_parse_params_text_accepts_runs_of_whitespace_crlf_blank_and_indented_comments():
    text = "  # indented comment\r\n\r\n1   1 \t A_B1   -3\t6  \r\n\t\n1 1 X 1e-3 9"
    entries = parse_params_text(text)
    assert [_key(e) for e in entries] == [(1, 1, "A_B1", -3, 6), (1, 1, "X", 0.001, 9)]
    assert [e.line for e in entries] == [3, 5]


def test_parse_params_text_integer_text_for_real_is_float():
    (e,) = parse_params_text("1 1 MPC_THR_MIN 1 9")
    assert e.value == 1.0 and isinstance(e.value, float)


@pytest.mark.parametrize("text,line,needle", [
    ("1\t1\tA\t1", 1, "expected 5 columns"),
    ("# c\n1\t1\tA\t1\t6\t7", 2, "expected 5 columns"),
    ("1 1 A 1 6 # trailing comment", 1, "expected 5 columns"),
    ("\n\nx\t1\tA\t1\t6", 3, "vehicle id is not an integer"),
    ("1\t1.0\tA\t1\t6", 1, "component id is not an integer"),
    ("256\t1\tA\t1\t6", 1, "vehicle id must be an integer 0..255"),
    ("1\t-1\tA\t1\t6", 1, "component id must be an integer 0..255"),
    ("1\t1\tA\tabc\t9", 1, "value of A is not a number"),
    ("1\t1\tA\t0x10\t6", 1, "value of A is not a number"),
    ("1\t1\tA\t1_0\t9", 1, "value of A is not a number"),
    ("1\t1\tA\t1\tREAL", 1, "type of A is not an integer"),
    ("1\t1\tA\t1\t0", 1, "unknown MAV_PARAM_TYPE 0"),
    ("1\t1\tA\t1\t11", 1, "unknown MAV_PARAM_TYPE 11"),
    ("1\t1\tA\t1.5\t6", 1, "INT32 value of A is not an integer"),
    ("1\t1\tA\t1.0\t6", 1, "INT32 value of A is not an integer"),
    ("1\t1\tA\t1e3\t6", 1, "INT32 value of A is not an integer"),
    ("1\t1\tA\tnan\t6", 1, "INT32 value of A is not an integer"),
    ("1\t1\tA\t2147483648\t6", 1, "out of range -2147483648..2147483647"),
    ("1\t1\tA\t-2147483649\t6", 1, "out of range"),
    ("1\t1\tA\t256\t1", 1, "UINT8 value of A out of range 0..255"),
    ("1\t1\tA\t-1\t5", 1, "UINT32 value of A out of range"),
    ("1\t1\tA\tnan\t9", 1, "REAL32 value of A is not finite"),
    ("1\t1\tA\t-inf\t9", 1, "not finite"),
    ("1\t1\tA\tInfinity\t10", 1, "REAL64 value of A is not finite"),
    ("1\t1\tA\t1e999\t9", 1, "not finite"),
    ("1\t1\tA\t3.5e38\t9", 1, "does not fit in a float32"),
    ("1\t1\tABCDEFGHIJKLMNOPQ\t1\t6", 1, "17 characters long, at most 16"),
    ("1\t1\tMAV-1\t1\t6", 1, "characters other than"),
    ("1\t1\t1ABC\t1\t6", 1, "does not start with a letter"),
    ("1\t1\tCOM_ÖF\t1\t6", 1, "characters other than"),
    ("1\t1\tA\t1\t6\n# x\n1\t2\tA\t2\t6", 3, "duplicate parameter A (first at line 1)"),
])
def test_parse_params_text_errors_name_file_and_line(text, line, needle):
    with pytest.raises(ParamFileError) as info:
        parse_params_text(text, "f.params")
    err = info.value
    assert str(err).startswith(f"f.params:{line}: ")
    assert needle in str(err)
    assert (err.source, err.line) == ("f.params", line)
    assert isinstance(err, ConfigError) and isinstance(err, ValueError)


def test_parse_params_text_sixteen_char_name_is_fine():
    (e,) = parse_params_text("1 1 ABCDEFGHIJKLMNOP 1 6")
    assert e.name == "ABCDEFGHIJKLMNOP"


def test_param_entry_validates_on_construction():
    with pytest.raises(ParamFileError, match=r"^x:7: INT32 value of A must be an integer"):
        ParamEntry(1, 1, "A", 1.5, 6, 7, "x")
    with pytest.raises(ParamFileError, match="must be an integer"):
        ParamEntry(1, 1, "A", True, 6)
    assert ParamEntry(1, 1, "A", 2, 9).value == 2.0


def test_param_file_error_pickles():
    import pickle
    err = ParamFileError("bad", "f.params", 3)
    back = pickle.loads(pickle.dumps(err))
    assert (str(back), back.line, back.source) == (str(err), 3, "f.params")


def test_parse_params_file_reads_bom_and_reports_non_utf8_line(tmp_path):
    p = tmp_path / "a.params"
    p.write_bytes(b"\xef\xbb\xbf# c\n1\t1\tA\t1\t6\n")
    (e,) = parse_params_file(p)
    assert (e.name, e.line, e.source) == ("A", 2, str(p))
    q = tmp_path / "b.params"
    q.write_bytes(b"1\t1\tA\t1\t6\n1\t1\tB\t\xff\t6\n")
    with pytest.raises(ParamFileError, match=rf"^{q}:2: not UTF-8"):
        parse_params_file(q)


_name = st.from_regex(r"\A[A-Za-z][A-Za-z0-9_]{0,15}\Z")
_f32_values = st.floats(width=32, allow_nan=False, allow_infinity=False)


@st.composite
def _entry(draw):
    ptype = draw(st.sampled_from(sorted(PARAM_TYPE_NAMES)))
    lo, hi = {1: (0, 255), 2: (-128, 127), 3: (0, 65535), 4: (-32768, 32767), 5: (0, 2**32 - 1),
              6: (-2**31, 2**31 - 1), 7: (0, 2**64 - 1), 8: (-2**63, 2**63 - 1)}.get(ptype, (0, 0))
    if ptype == 9:
        value = draw(_f32_values)
    elif ptype == 10:
        value = draw(st.floats(allow_nan=False, allow_infinity=False))
    else:
        value = draw(st.integers(lo, hi))
    return ParamEntry(draw(st.integers(0, 255)), draw(st.integers(0, 255)), draw(_name), value, ptype)


@FUZZ
@given(st.lists(_entry(), max_size=20, unique_by=lambda e: e.name), st.text(max_size=40))
def test_format_then_parse_round_trips(entries, header):
    text = format_params(entries, header)
    back = parse_params_text(text)
    assert [_key(e) for e in back] == [_key(e) for e in entries]
    assert format_params(back, header) == text


def test_format_params_writes_qgc_loadable_rows():
    entries = parse_params_text(EXAMPLE)
    text = format_params(entries)
    lines = text.splitlines()
    assert lines[:3] == ["# Onboard parameters for Vehicle 1", "#",
                         "# Vehicle-Id Component-Id Name Value Type"]
    assert lines[3:] == ["1\t1\tCOM_OF_LOSS_T\t0.5\t9", "1\t1\tMAV_1_CONFIG\t102\t6"]
    assert text.endswith("\n")
    assert format_params(entries, header="") == "1\t1\tCOM_OF_LOSS_T\t0.5\t9\n1\t1\tMAV_1_CONFIG\t102\t6\n"


@FUZZ
@given(st.text())
def test_parse_params_text_fuzz_any_text_entries_or_param_file_error(text):
    try:
        entries = parse_params_text(text, "fuzz")
    except ParamFileError as err:
        assert str(err).startswith("fuzz:")
        assert 1 <= err.line <= text.count("\n") + 1
    else:
        assert all(isinstance(e, ParamEntry) for e in entries)


_token = st.sampled_from(["1", "0", "-1", "256", "6", "9", "11", "1.5", "1e3", "nan", "inf", "0.5",
                          "MAV_1_CONFIG", "A", "ABCDEFGHIJKLMNOPQ", "é", "#", "# x", "", "1e999",
                          "2147483648", "3.5e38", "+7", ".5", "5."])
_line = st.tuples(st.lists(_token, max_size=7), st.sampled_from(["\t", " ", "  \t"])).map(
    lambda t: t[1].join(t[0]))


@FUZZ
@given(st.lists(_line, max_size=8).map("\n".join))
def test_parse_params_text_fuzz_token_soup_entries_or_param_file_error(text):
    try:
        entries = parse_params_text(text, "soup")
    except ParamFileError as err:
        assert str(err).startswith(f"soup:{err.line}: ") and err.line >= 1
    else:
        assert len({e.name for e in entries}) == len(entries)


# --------------------------------------------------------------------------- merge


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_load_params_files_merges_and_accepts_equal_duplicates(tmp_path):
    a = _write(tmp_path, "a.params", "1\t1\tA\t0.5\t9\n1\t1\tB\t1\t6\n")
    b = _write(tmp_path, "b.params", "1\t1\tC\t2\t6\n1\t1\tA\t0.50\t9\n")
    merged = load_params_files([a, b])
    assert list(merged) == ["A", "B", "C"]
    assert merged["A"].source == str(a)
    assert list(load_params_files(str(a))) == ["A", "B"]


def test_load_params_files_conflict_names_both_places(tmp_path):
    a = _write(tmp_path, "a.params", "# x\n1\t1\tA\t0.5\t9\n")
    b = _write(tmp_path, "b.params", "1\t1\tB\t1\t6\n\n1\t1\tA\t0.6\t9\n")
    with pytest.raises(ParamFileError) as info:
        load_params_files([a, b])
    msg = str(info.value)
    assert msg.startswith(f"{b}:3: ") and f"{a}:2" in msg and "0.5" in msg and "0.6" in msg


def test_load_params_files_type_difference_is_a_conflict(tmp_path):
    a = _write(tmp_path, "a.params", "1\t1\tA\t1\t6\n")
    b = _write(tmp_path, "b.params", "1\t1\tA\t1\t9\n")
    with pytest.raises(ParamFileError, match="type 9.*type 6"):
        load_params_files([a, b])


# --------------------------------------------------------------------------- byte-wise encoding


def test_encode_int32_copies_the_bytes_into_the_float():
    f = encode_param_float(102, MAV_PARAM_TYPE_INT32)
    assert struct.pack("<f", f) == struct.pack("<i", 102)
    assert f == pytest.approx(1.4293e-43, rel=1e-4)   # a denormal, not 102.0
    assert decode_param_float(f, MAV_PARAM_TYPE_INT32) == 102
    assert encode_param_float(921600, 6) == struct.unpack("<f", struct.pack("<i", 921600))[0]


def test_decode_shows_the_float_as_int_bug_of_px4_19274():
    # 3.0 sent as a plain float for an INT32 parameter is stored as 1077936128 (0x40400000)
    assert decode_param_float(3.0, MAV_PARAM_TYPE_INT32) == 1077936128
    assert decode_param_float(-1.0, MAV_PARAM_TYPE_INT32) == struct.unpack("<i", struct.pack("<f", -1.0))[0]


def test_encode_real32_rounds_to_float32():
    f = encode_param_float(0.15, MAV_PARAM_TYPE_REAL32)
    assert f == _f32(0.15) and f != 0.15
    assert decode_param_float(f, MAV_PARAM_TYPE_REAL32) == f


@pytest.mark.parametrize("value,ptype,raw", [
    (255, 1, b"\xff\x00\x00\x00"), (-1, 2, b"\xff\x00\x00\x00"), (0xBEEF, 3, b"\xef\xbe\x00\x00"),
    (-2, 4, b"\xfe\xff\x00\x00"), (0x01020304, 5, b"\x04\x03\x02\x01"), (-1, 6, b"\xff\xff\xff\xff"),
])
def test_encode_small_integer_types_bytewise(value, ptype, raw):
    f = encode_param_float(value, ptype)
    assert struct.pack("<f", f) == raw
    assert decode_param_float(f, ptype) == value


def _is_snan_bits(v: int) -> bool:
    bits = v & 0xFFFFFFFF
    return (bits & 0x7FC00000) == 0x7F800000 and bool(bits & 0x003FFFFF)


@FUZZ
@given(st.integers(-2**31, 2**31 - 1))
def test_int32_encode_decode_round_trip(v):
    if _is_snan_bits(v):
        with pytest.raises(ConfigError, match="signalling-NaN"):
            encode_param_float(v, MAV_PARAM_TYPE_INT32)
    else:
        f = encode_param_float(v, MAV_PARAM_TYPE_INT32)
        assert struct.pack("<f", f) == struct.pack("<i", v)
        assert decode_param_float(f, MAV_PARAM_TYPE_INT32) == v


@FUZZ
@given(_f32_values)
def test_real32_encode_decode_round_trip(x):
    f = encode_param_float(x, MAV_PARAM_TYPE_REAL32)
    assert f == x and decode_param_float(f, MAV_PARAM_TYPE_REAL32) == x


@pytest.mark.parametrize("value,ptype,needle", [
    (1, 7, "UINT64 does not fit"), (1, 8, "INT64"), (1.0, 10, "REAL64"), (1, 0, "unknown"),
    (1, 11, "unknown"), (2**31, 6, "out of range"), (1.5, 6, "must be an integer"),
    ("1", 6, "must be an integer"), (math.nan, 9, "finite"), (1e39, 9, "float32"),
    (2139095041, 6, "signalling-NaN"), (-4194305, 6, "signalling-NaN"),
])
def test_encode_param_float_rejects(value, ptype, needle):
    with pytest.raises(ConfigError, match=needle):
        encode_param_float(value, ptype)


def test_encode_accepts_integral_float_for_int32_and_decode_rejects_64_bit():
    assert decode_param_float(encode_param_float(4.0, 6), 6) == 4
    with pytest.raises(ConfigError):
        decode_param_float(0.0, 8)


# --------------------------------------------------------------------------- shipped files


def _shipped():
    return firmware_params.params_files()


def test_shipped_param_files_exist():
    names = {p.name for p in _shipped()}
    assert set(COMPONENT_FILES) | {ALL_FILE, MAIN_FILE} <= names


@pytest.mark.parametrize("path", _shipped(), ids=lambda p: p.name)
def test_shipped_param_file_parses_and_is_qgc_loadable(path):
    entries = parse_params_file(path)
    assert entries, path
    assert {e.type for e in entries} <= {MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32}  # PX4 types
    assert {(e.sysid, e.compid) for e in entries} == {(1, 1)}
    for raw in path.read_text().splitlines():
        # QGC: '#' in column 0 = comment; anything else must split into exactly 5 fields on tabs
        if raw.startswith("#") or not raw:
            continue
        assert raw.count("\t") == 4 and raw == raw.strip(), repr(raw)


def test_shipped_component_files_merge_without_conflict_into_the_all_file():
    merged = load_params_files([FIRMWARE / f for f in COMPONENT_FILES])
    everything = parse_params_file(FIRMWARE / ALL_FILE)
    assert [_key(e) for e in everything] == [_key(e) for e in merged.values()]
    # and the all file agrees with every component file (no conflict either way)
    load_params_files([FIRMWARE / ALL_FILE, *[FIRMWARE / f for f in COMPONENT_FILES]])


def test_shipped_px4_main_link_file_uses_the_new_names_and_merges():
    main = {e.name: e.value for e in parse_params_file(FIRMWARE / MAIN_FILE)}
    old = {e.name: e.value for e in parse_params_file(FIRMWARE / "companion_link.params")}
    old.update({e.name: e.value for e in parse_params_file(FIRMWARE / "hardware_telem2.params")})
    assert main["SER_TEL2_PROTO"] == 1 and main["SER_TEL1_PROTO"] == 1
    assert not any(n.endswith("_CONFIG") for n in main)
    assert not any(n.endswith("_PROTO") for n in old)
    assert old["MAV_1_CONFIG"] == 102
    for n in ("MAV_1_MODE", "MAV_1_RATE", "MAV_1_FORWARD", "SER_TEL2_BAUD", "MAV_FWDEXTSP"):
        assert main[n] == old[n]
    load_params_files([FIRMWARE / MAIN_FILE, *[FIRMWARE / f for f in COMPONENT_FILES[1:]]])


def test_shipped_all_file_passes_the_preflight_rules():
    values = {n: e.value for n, e in load_params_files([FIRMWARE / ALL_FILE]).items()}
    for req in SAFETY_REQUIREMENTS:
        assert req.check(values[req.name]), req.name
    for req in expected_requirements(expected_for_preflight(0.55)):
        assert req.check(values[req.name]), req.name
    assert {n: values[n] for n in RATE_GAIN_NAMES} == dict(PX4_DEFAULT_RATE_GAINS)


def test_shipped_hover_thrust_matches_the_sitl_paper_airframe():
    vehicle = pytest.importorskip("sitl.vehicle")
    values = load_params_files([FIRMWARE / ALL_FILE])
    assert values["MPC_THR_HOVER"].value == pytest.approx(vehicle.paper_vehicle().hover_thrust_norm,
                                                          abs=0.005)


def test_shipped_readme_explains_every_parameter():
    readme = (FIRMWARE / "README.md").read_text()
    names = {e.name for p in _shipped() for e in parse_params_file(p)}
    assert not [n for n in sorted(names) if f"`{n}`" not in readme]


# --------------------------------------------------------------------------- reboot set


@pytest.mark.parametrize("name,expected", [
    ("MAV_1_CONFIG", True), ("MAV_0_MODE", True), ("MAV_2_RATE", True), ("MAV_1_FORWARD", True),
    ("SER_TEL2_BAUD", True), ("SER_TEL2_PROTO", True), ("EKF2_HGT_REF", True),
    ("EKF2_RNG_DELAY", True), ("SYS_AUTOSTART", True), ("CA_ROTOR0_PX", True),
    ("SENS_TFMINI_CFG", True), ("GPS_1_CONFIG", True),
    ("MAV_FWDEXTSP", False), ("COM_OF_LOSS_T", False), ("MC_ROLLRATE_P", False),
    ("EKF2_RNG_CTRL", False), ("MPC_THR_HOVER", False),
])
def test_is_reboot_required(name, expected):
    assert is_reboot_required(name) is expected


# --------------------------------------------------------------------------- fake vehicle


class FakeVehicle:
    """Implements just ``param_read`` / ``param_set`` of AutopilotLink, with PX4's storage rule.

    ``store``: name -> (value, vehicle MAV_PARAM_TYPE). ``param_set`` encodes byte-wise with the
    *caller's* type (as the real link does) and PX4 reinterprets the 4 bytes with the *vehicle's*
    type, so a type mix-up shows up as garbage exactly as on hardware.
    """

    def __init__(self, store, *, read_timeouts=None, set_timeouts=None, lose_echo=(),
                 clamp=None):
        self.store = {k: tuple(v) for k, v in store.items()}
        self.read_timeouts = dict(read_timeouts or {})   # name -> how many reads time out first
        self.set_timeouts = dict(set_timeouts or {})
        self.lose_echo = set(lose_echo)                  # the write lands but the echo is lost
        self.clamp = dict(clamp or {})                   # name -> (lo, hi) the vehicle enforces
        self.sets: list[tuple[str, float | int, int]] = []
        self.reads: list[str] = []

    async def param_read(self, name, timeout_s=1.0):
        await asyncio.sleep(0)
        self.reads.append(name)
        if self.read_timeouts.get(name, 0) > 0:
            self.read_timeouts[name] -= 1
            raise LinkTimeout(f"no PARAM_VALUE for {name}")
        if name not in self.store:
            raise LinkTimeout(f"no PARAM_VALUE for {name}")
        return self.store[name]

    async def param_set(self, name, value, param_type, timeout_s=1.0):
        await asyncio.sleep(0)
        self.sets.append((name, value, param_type))
        if self.set_timeouts.get(name, 0) > 0:
            self.set_timeouts[name] -= 1
            raise LinkTimeout(f"no echo for {name}")
        if name not in self.store:
            raise LinkTimeout(f"no echo for {name}")
        wire = encode_param_float(value, param_type)            # what the link puts on the wire
        vtype = self.store[name][1]
        stored = decode_param_float(wire, vtype)                 # what PX4 makes of the bytes
        if name in self.clamp:
            lo, hi = self.clamp[name]
            stored = min(max(stored, lo), hi)
        self.store[name] = (stored, vtype)
        if name in self.lose_echo:
            self.lose_echo.discard(name)
            raise LinkTimeout(f"echo for {name} lost")
        return stored


def run(coro, timeout_s=5.0):
    async def main():
        async with asyncio.timeout(timeout_s):
            return await coro
    return asyncio.run(main())


def _entries(text):
    return parse_params_text(text, "t.params")


FILE = _entries("1\t1\tMAV_1_CONFIG\t102\t6\n1\t1\tCOM_OF_LOSS_T\t0.5\t9\n1\t1\tMC_ROLLRATE_P\t0.15\t9\n")


def _px4_defaults():
    return {"MAV_1_CONFIG": (0, 6), "COM_OF_LOSS_T": (1.0, 9), "MC_ROLLRATE_P": (_f32(0.15), 9)}


def test_check_params_reports_ok_different_and_missing():
    v = FakeVehicle({"MAV_1_CONFIG": (102, 6), "COM_OF_LOSS_T": (1.0, 9)})
    diffs = run(check_params(v, FILE))
    by = {d.name: d for d in diffs}
    assert [d.name for d in diffs] == ["MAV_1_CONFIG", "COM_OF_LOSS_T", "MC_ROLLRATE_P"]
    assert by["MAV_1_CONFIG"].ok and by["MAV_1_CONFIG"].reboot_required
    assert not by["COM_OF_LOSS_T"].ok and by["COM_OF_LOSS_T"].actual == 1.0
    assert not by["COM_OF_LOSS_T"].reboot_required
    missing = by["MC_ROLLRATE_P"]
    assert missing.actual is None and missing.missing and not missing.ok
    assert "missing on vehicle" in missing.note
    assert v.sets == []                                       # check never writes


def test_check_params_float32_equality_and_retry_after_a_lost_reply():
    v = FakeVehicle({"MAV_1_CONFIG": (102, 6), "COM_OF_LOSS_T": (_f32(0.5), 9),
                     "MC_ROLLRATE_P": (_f32(0.15), 9)}, read_timeouts={"MC_ROLLRATE_P": 1})
    diffs = run(check_params(v, FILE, retries=2))
    assert all(d.ok for d in diffs), diffs
    assert v.reads.count("MC_ROLLRATE_P") == 2


def test_check_params_type_mismatch_is_not_ok():
    v = FakeVehicle({"MAV_1_CONFIG": (102.0, 9), "COM_OF_LOSS_T": (0.5, 9),
                     "MC_ROLLRATE_P": (0.15, 9)})
    (d, *_rest) = run(check_params(v, FILE))
    assert not d.ok and "type mismatch" in d.note and "REAL32" in d.note


def test_apply_params_writes_only_differences_bytewise_and_verifies():
    v = FakeVehicle(_px4_defaults())
    diffs = run(apply_params(v, FILE))
    assert all(d.ok for d in diffs), diffs
    assert [s[0] for s in v.sets] == ["MAV_1_CONFIG", "COM_OF_LOSS_T"]    # MC_ROLLRATE_P already set
    assert v.store["MAV_1_CONFIG"] == (102, 6)      # the INT32 survived: byte-wise, not 102.0
    by = {d.name: d for d in diffs}
    assert by["MAV_1_CONFIG"].changed and by["MAV_1_CONFIG"].previous == 0
    assert not by["MC_ROLLRATE_P"].changed
    summary = format_apply_summary(diffs)
    assert "changed 2" in summary and "MAV_1_CONFIG 0 -> 102" in summary
    assert "REBOOT" in summary and "MAV_1_CONFIG" in summary.split("REBOOT")[1]
    assert "COM_OF_LOSS_T" not in summary.split("REBOOT")[1]
    # and a check afterwards is clean
    assert all(d.ok for d in run(check_params(v, FILE)))


def test_apply_params_without_reboot_relevant_change_says_so():
    v = FakeVehicle(_px4_defaults() | {"MAV_1_CONFIG": (102, 6)})
    assert "no reboot needed" in format_apply_summary(run(apply_params(v, FILE)))


def test_apply_params_missing_and_type_mismatch_are_reported_not_written():
    v = FakeVehicle({"MAV_1_CONFIG": (0.0, 9), "COM_OF_LOSS_T": (1.0, 9)})
    diffs = run(apply_params(v, FILE))
    by = {d.name: d for d in diffs}
    assert not by["MAV_1_CONFIG"].ok and "type mismatch" in by["MAV_1_CONFIG"].note
    assert by["MC_ROLLRATE_P"].actual is None and "missing on vehicle" in by["MC_ROLLRATE_P"].note
    assert [s[0] for s in v.sets] == ["COM_OF_LOSS_T"]
    assert v.store["MAV_1_CONFIG"] == (0.0, 9)
    summary = format_apply_summary(diffs)
    assert "FAILED 2" in summary and "MISSING" in summary


def test_apply_params_retries_timeouts_and_recovers_a_lost_echo():
    v = FakeVehicle(_px4_defaults(), set_timeouts={"MAV_1_CONFIG": 2}, lose_echo={"COM_OF_LOSS_T"})
    diffs = run(apply_params(v, FILE, retries=3))
    assert all(d.ok for d in diffs), diffs
    assert [s[0] for s in v.sets].count("MAV_1_CONFIG") == 3


def test_apply_params_gives_up_after_retries():
    v = FakeVehicle(_px4_defaults(), set_timeouts={"MAV_1_CONFIG": 5})
    (d, *_rest) = run(apply_params(v, FILE, retries=2))
    assert not d.ok and "PARAM_SET failed after 2" in d.note and d.actual == 0
    assert [s[0] for s in v.sets].count("MAV_1_CONFIG") == 2


def test_apply_params_wrong_echo_is_a_failure():
    v = FakeVehicle(_px4_defaults(), clamp={"COM_OF_LOSS_T": (0.8, 60.0)})
    diffs = run(apply_params(v, FILE))
    d = {x.name: x for x in diffs}["COM_OF_LOSS_T"]
    assert not d.ok and "echoed 0.8" in d.note


def test_apply_params_does_not_repeat_a_refused_write():
    class Refusing(FakeVehicle):
        async def param_set(self, name, value, param_type, timeout_s=1.0):
            self.sets.append((name, value, param_type))
            raise LinkError(f"parameter {name}: set to {value}, autopilot reports 1.0")
    v = Refusing(_px4_defaults())
    diffs = run(apply_params(v, FILE, retries=3))
    d = {x.name: x for x in diffs}["COM_OF_LOSS_T"]
    assert not d.ok and "refused" in d.note and d.actual == 1.0 and d.previous == 1.0
    assert [s[0] for s in v.sets].count("COM_OF_LOSS_T") == 1


def test_apply_params_refuses_unsendable_values():
    v = FakeVehicle({"X": (0, 6)})
    (d,) = run(apply_params(v, [ParamEntry(1, 1, "X", 2139095041, 6)]))
    assert not d.ok and "not sent" in d.note and v.sets == []


def test_apply_params_propagates_a_dead_link():
    class Dead:
        async def param_read(self, name, timeout_s=1.0):
            raise LinkError("closed")
    with pytest.raises(LinkError, match="closed"):
        run(apply_params(Dead(), FILE))


def test_format_diff_table_lists_every_parameter_and_a_summary():
    diffs = [ParamDiff("MAV_1_CONFIG", 102, 102, 6, True, True),
             ParamDiff("COM_OF_LOSS_T", 0.5, 1.0, 9, False, False),
             ParamDiff("MC_ROLLRATE_P", 0.15, None, 9, False, False, note="missing on vehicle"),
             ParamDiff("MPC_THR_HOVER", 0.55, _f32(0.55), 9, True, False, previous=0.5)]
    table = format_diff_table(diffs)
    lines = table.splitlines()
    assert lines[0].split() == ["NAME", "EXPECTED", "VEHICLE", "REBOOT", "STATUS"]
    assert "MAV_1_CONFIG" in lines[1] and "yes" in lines[1] and lines[1].endswith("ok")
    assert "MISSING on vehicle" in lines[3]
    assert "changed (was 0.5)" in lines[4]
    assert lines[-1] == "4 parameters: 2 ok, 1 different/failed, 1 missing on vehicle"


# --------------------------------------------------------------------------- preflight


def _good_vehicle(**over):
    store = {e.name: (e.value if e.type == 6 else _f32(e.value), e.type)
             for e in load_params_files([FIRMWARE / ALL_FILE]).values()}
    for k, v in over.items():
        if v is None:
            store.pop(k)
        else:
            store[k] = (v, store[k][1])
    return FakeVehicle(store)


EXPECTED = expected_for_preflight(0.55)


def test_preflight_param_check_passes_with_the_shipped_parameters():
    assert run(preflight_param_check(_good_vehicle(), EXPECTED)) == []


@pytest.mark.parametrize("name,value", [
    ("COM_OF_LOSS_T", 0.0), ("COM_OF_LOSS_T", 1.5), ("COM_OBL_RC_ACT", 0), ("COM_OBL_RC_ACT", 3),
    ("COM_OBL_RC_ACT", 6), ("COM_OBL_RC_ACT", 7), ("COM_OBL_RC_ACT", 1082130432),  # 4.0 as bits
    ("MAV_FWDEXTSP", 0), ("COM_DISARM_LAND", 0.0), ("COM_DISARM_LAND", -1.0),
    ("MPC_THR_HOVER", 0.7), ("MPC_THR_HOVER", 0.44), ("MC_ROLLRATE_P", 0.2),
    ("MC_PITCHRATE_I", 0.1), ("MC_ROLLRATE_D", 0.004), ("MC_PITCHRATE_K", 0.85),
])
def test_preflight_param_check_names_parameter_and_fix(name, value):
    problems = run(preflight_param_check(_good_vehicle(**{name: value}), EXPECTED))
    assert len(problems) == 1, problems
    assert problems[0].startswith(f"{name} = ") and "Fix: " in problems[0]


@pytest.mark.parametrize("name,value", [
    ("COM_OF_LOSS_T", 1.0), ("COM_OF_LOSS_T", 0.1), ("COM_OBL_RC_ACT", 5), ("MPC_THR_HOVER", 0.64),
    ("MC_ROLLRATE_P", 0.16), ("MC_PITCHRATE_D", 0.0028), ("COM_DISARM_LAND", 5.0),
])
def test_preflight_param_check_accepts_values_inside_the_limits(name, value):
    assert run(preflight_param_check(_good_vehicle(**{name: value}), EXPECTED)) == []


def test_preflight_param_check_missing_parameter_is_a_failure_not_a_skip():
    problems = run(preflight_param_check(_good_vehicle(MAV_FWDEXTSP=None), EXPECTED))
    assert len(problems) == 1
    assert problems[0].startswith("MAV_FWDEXTSP: missing on vehicle") and "Fix: " in problems[0]


def test_preflight_param_check_needs_the_controller_expectations():
    with pytest.raises(ConfigError, match="MC_PITCHRATE_K"):
        run(preflight_param_check(_good_vehicle(), {k: v for k, v in EXPECTED.items()
                                                    if k != "MC_PITCHRATE_K"}))
    with pytest.raises(ConfigError, match="finite"):
        expected_requirements(EXPECTED | {"MPC_THR_HOVER": math.nan})


def test_expected_for_preflight_takes_custom_gains():
    exp = expected_for_preflight(0.4, {n: 1.0 for n in RATE_GAIN_NAMES})
    assert exp["MPC_THR_HOVER"] == 0.4 and exp["MC_ROLLRATE_P"] == 1.0
    problems = run(preflight_param_check(_good_vehicle(), exp))
    assert {p.split(" ")[0] for p in problems} == {"MPC_THR_HOVER", *RATE_GAIN_NAMES} - {
        "MC_ROLLRATE_K", "MC_PITCHRATE_K"}


# --------------------------------------------------------------------------- SITL end to end
# The real pymavlink link (companion.link.factory.open_link) talks real MAVLink bytes to the
# in-process SITL (sitl.sim.Simulation) over an in-memory transport, in lockstep: the driver steps
# the simulation (1 ms) up to the companion clock's next deadline, as harness.lockstep does.


def _sitl_available() -> bool:
    try:
        import companion.link.factory  # noqa: F401
        import sitl.sim  # noqa: F401
    except ImportError:
        return False
    return True


needs_sitl = pytest.mark.skipif(not _sitl_available(), reason="needs companion.link.factory and sitl.sim")


def _run_against_sitl(body, *, max_sim_s=120.0, param_overrides=None):
    """Start a ground-start SITL + real link, run ``await body(link, sim)``, return its result."""
    from companion.clock import ManualClock, settle
    from companion.link.factory import open_link
    from companion.link.transport import MemoryTransport
    from sitl.plant import PlantConfig
    from sitl.sim import SimConfig, Simulation

    sim = Simulation(SimConfig(plant=PlantConfig(start="ground"), seed=0,
                               param_overrides=dict(param_overrides or {})))

    async def main():
        clock = ManualClock(0)
        transport = MemoryTransport(sim.write)
        sim.set_receiver(transport.feed)
        link = open_link(transport, backend="pymavlink", clock=clock)

        async def session():
            await link.start(timeout_s=5.0)
            try:
                return await body(link, sim)
            finally:
                await link.close()

        task = asyncio.ensure_future(session())
        step_ns = int(round(sim.cfg.physics_dt_s * 1e9))
        sim_ns, max_ns = 0, int(max_sim_s * 1e9)
        await settle()
        while not task.done() and sim_ns < max_ns:
            nd = clock.next_deadline_ns()
            target = min(nd if nd is not None else sim_ns + step_ns, max_ns)
            while sim_ns < target:
                sim.step()
                sim_ns += step_ns
            clock.advance_to(sim_ns)
            await settle()
        if not task.done():
            task.cancel()
        return await task

    async def guarded():
        async with asyncio.timeout(120.0):     # wall clock: a hang fails fast
            return await main()

    return asyncio.run(guarded()), sim


@needs_sitl
def test_params_tool_sitl_e2e_apply_then_check_through_the_real_link():
    # with the hardware-only serial port file: MAV_1_CONFIG probes the byte-wise INT32 path
    entries = list(load_params_files([FIRMWARE / ALL_FILE, FIRMWARE / "hardware_telem2.params"]).values())

    async def body(link, sim):
        t = 0.3   # s of simulated time per request; the SITL answers within milliseconds
        before = await check_params(link, entries, timeout_s=t)
        applied = await apply_params(link, entries, timeout_s=t)
        after = await check_params(link, entries, timeout_s=t)
        problems = await preflight_param_check(link, expected_for_preflight(0.55), timeout_s=t)
        return before, applied, after, problems

    (before, applied, after, problems), sim = _run_against_sitl(body)
    known = set(sim.params.names())
    missing = {e.name for e in entries} - known
    # every parameter the SITL does not model is reported missing (never skipped) ...
    assert {d.name for d in after if d.missing} == missing
    assert all("missing on vehicle" in d.note for d in applied if d.name in missing)
    # ... and every one it has ends up with the file's value, on the vehicle's own store too
    assert all(d.ok for d in applied if d.name in known), [d for d in applied if not d.ok and d.name in known]
    assert all(d.ok for d in after if d.name in known), [d for d in after if not d.ok and d.name in known]
    by_name = {e.name: e for e in entries}
    for name in known & set(by_name):
        e = by_name[name]
        assert sim.params.type_of(name) == e.type
        got = sim.params[name]
        assert (got == e.value) if e.type == MAV_PARAM_TYPE_INT32 else got == pytest.approx(e.value, rel=1e-6)
    assert sim.params["MAV_1_CONFIG"] == 102          # byte-wise INT32 made it through intact
    changed = {d.name for d in applied if d.changed}
    assert changed == {d.name for d in before if not d.ok and not d.missing}
    assert "MAV_1_CONFIG" in changed and "REBOOT" in format_apply_summary(applied)
    assert problems == []
    assert len(format_diff_table(after).splitlines()) == len(entries) + 2


@needs_sitl
def test_params_tool_sitl_e2e_preflight_catches_px4_defaults():
    async def body(link, sim):
        return await preflight_param_check(link, expected_for_preflight(0.55), timeout_s=0.3)

    problems, sim = _run_against_sitl(body, param_overrides={"COM_OBL_RC_ACT": 0, "COM_OF_LOSS_T": 2.0,
                                                             "MC_ROLLRATE_P": 0.3})
    assert [p.split(" ")[0] for p in problems] == ["COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MC_ROLLRATE_P"]
