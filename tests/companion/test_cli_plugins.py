"""The ``companion`` CLI finds the harness's ``demo`` and ``campaign`` through an entry point and
works without them (a product-only install)."""

from __future__ import annotations

from importlib.metadata import entry_points

import pytest

import companion.cli as cli


def test_the_harness_registers_demo_and_campaign_through_the_entry_point():
    eps = {ep.name: ep.value for ep in entry_points(group=cli.COMMANDS_GROUP)}
    assert eps.get("harness") == "harness.cli:register", (
        f"entry point group {cli.COMMANDS_GROUP} has {eps}: the installed package metadata is stale, "
        "re-run `pip install -e '.[test]'`")
    _, commands = cli._build_parser()                   # noqa: SLF001
    assert {"fly", "demo", "campaign", "replay", "report", "params", "config"} <= set(commands)
    assert commands["campaign"].get_default("argv_handler") is not None
    assert commands["demo"].get_default("handler") is not None


def test_campaign_gets_its_own_argv(monkeypatch):
    seen: list[list[str]] = []

    def register(sub):
        p = sub.add_parser("campaign", add_help=False)
        p.set_defaults(argv_handler=lambda argv: seen.append(argv) or 7)
    monkeypatch.setattr(cli, "command_plugins", lambda: [register])
    assert cli.main(["campaign", "--runs", "3", "--out", "x"]) == 7
    assert seen == [["--runs", "3", "--out", "x"]]


@pytest.mark.parametrize("cmd", ["demo", "campaign"])
def test_without_the_harness_demo_says_so_in_one_line(monkeypatch, capsys, cmd):
    monkeypatch.setattr(cli, "entry_points", lambda group: [])
    assert cli.main([cmd, "--seed", "1"]) == cli.EXIT_USAGE
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"companion {cmd}: the test harness is not installed")


def test_without_the_harness_help_still_works(monkeypatch, capsys):
    monkeypatch.setattr(cli, "entry_points", lambda group: [])
    with pytest.raises(SystemExit) as ei:
        cli.main(["--help"])
    assert ei.value.code == 0
    out = capsys.readouterr().out
    assert "{fly,identify,replay,report,params,config}" in out


def test_a_plugin_whose_module_is_gone_is_skipped(monkeypatch):
    class Gone:
        value = "no_such_harness.cli:register"

        def load(self):
            raise ModuleNotFoundError("No module named 'no_such_harness'", name="no_such_harness")
    monkeypatch.setattr(cli, "entry_points", lambda group: [Gone()])
    assert cli.command_plugins() == []
