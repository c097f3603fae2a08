"""Config: TOML round trip, errors that name the key and the allowed range."""

import pytest

from companion.config import AppConfig, load_config, parse_override, to_toml
from companion.errors import ConfigError


def test_config_default_round_trips_through_toml(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text(to_toml(AppConfig()))
    assert load_config(p) == AppConfig()


@pytest.mark.parametrize("key,value,needle", [
    ("loop.rate_hz", 5000.0, "loop.rate_hz"),
    ("mission.landing_duration_s", -1.0, "mission.landing_duration_s"),
    ("slope.roll_deg", float("nan"), "slope.roll_deg"),
    ("link.backend", "grpc", "link.backend"),
    ("failsafe.abort_action", "dance", "failsafe.abort_action"),
    ("mission.prestream_s", "long", "mission.prestream_s"),
    ("loop.bogus", 1, "bogus"),
])
def test_config_errors_name_the_key(key, value, needle):
    with pytest.raises(ConfigError, match=needle.replace(".", r"\.")):
        load_config(None, {key: value})


def test_config_bad_file_is_a_config_error(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[loop\nrate_hz = ")
    with pytest.raises(ConfigError, match="bad.toml"):
        load_config(p)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")


def test_parse_override_parses_toml_values():
    assert parse_override("loop.rate_hz=500") == ("loop.rate_hz", 500)
    assert parse_override("link.backend=mavsdk") == ("link.backend", "mavsdk")
    with pytest.raises(ConfigError):
        parse_override("nonsense")
