"""common.cli.service_app: the common options once, a service's own options on top."""

from __future__ import annotations

from typing import Annotated, Any

import pytest
import typer
from typer.testing import CliRunner

import common.cli as cli
from common.cli import Launch, service_app

runner = CliRunner()


def _body(ctx: Any) -> None:  # never run: run_cli is replaced below
    raise AssertionError("body called")


@pytest.fixture
def calls(monkeypatch: pytest.MonkeyPatch) -> list[dict[str, Any]]:
    seen: list[dict[str, Any]] = []

    def fake_run_cli(service: str, body: Any, profile: str, vehicle: Any, mode: Any,
                     connect: Any, listen: Any, log_level: str, sets: Any,
                     overrides: Any = None, zenoh_config: Any = None,
                     connect_timeout_s: Any = None) -> None:
        seen.append(dict(service=service, body=body, profile=profile, vehicle=vehicle,
                         mode=mode, connect=connect, listen=listen, log_level=log_level,
                         sets=sets, overrides=overrides, zenoh_config=zenoh_config,
                         connect_timeout_s=connect_timeout_s))

    monkeypatch.setattr(cli, "run_cli", fake_run_cli)
    return seen


def _options(
    speed: Annotated[float | None, typer.Option("--speed", help="K x real time")] = None,
    fresh: Annotated[bool, typer.Option("--fresh", help="start over")] = False,
) -> Launch:
    """Run the test service."""
    return Launch(overrides={"speed": speed, "resume": False if fresh else None},
                  sets=["a.b=1"] if fresh else [])


def test_common_and_own_options(calls: list[dict[str, Any]]) -> None:
    app = service_app("thing", "A test service.", _body, _options, default_profile="hil")
    res = runner.invoke(app, ["--vehicle", "uav7", "--mode", "client", "-e", "tcp/1.2.3.4:1",
                              "-e", "tcp/1.2.3.4:2", "--listen", "tcp/0.0.0.0:9",
                              "--log-level", "DEBUG", "--set", "x.y=2", "--speed", "4",
                              "--fresh", "--zenoh-config", "deploy/zenoh/onboard-client.json5",
                              "--connect-timeout", "2.5"])
    assert res.exit_code == 0, res.output
    [c] = calls
    assert c["connect_timeout_s"] == 2.5
    assert c["zenoh_config"] == "deploy/zenoh/onboard-client.json5"
    assert c["service"] == "thing" and c["body"] is _body and c["profile"] == "hil"
    assert c["vehicle"] == "uav7" and c["mode"] == "client" and c["log_level"] == "DEBUG"
    assert c["connect"] == ["tcp/1.2.3.4:1", "tcp/1.2.3.4:2"]
    assert c["listen"] == ["tcp/0.0.0.0:9"]
    assert c["sets"] == ["x.y=2", "a.b=1"]  # the user's --set first, the options' after
    assert c["overrides"] == {"speed": 4.0, "resume": False}


def test_flags_not_given_are_not_overrides(calls: list[dict[str, Any]]) -> None:
    app = service_app("thing", "A test service.", _body, _options)
    assert runner.invoke(app, ["-p", "sim-slam"]).exit_code == 0
    assert calls[0]["profile"] == "sim-slam"
    assert calls[0]["overrides"] == {} and calls[0]["sets"] == []
    assert calls[0]["connect_timeout_s"] is None  # the profile's, else wait forever


def test_dict_options_and_lazy_body(calls: list[dict[str, Any]]) -> None:
    def opts(gain: Annotated[float | None, typer.Option("--gain")] = None) -> dict[str, Any]:
        return {"reactive_gain_m": gain}

    app = service_app("thing", "A test service.", "common.clock:make_clock", opts)
    assert runner.invoke(app, ["--gain", "0.5"]).exit_code == 0
    from common.clock import make_clock

    assert calls[0]["body"] is make_clock
    assert calls[0]["overrides"] == {"reactive_gain_m": 0.5}


def test_no_options(calls: list[dict[str, Any]]) -> None:
    app = service_app("thing", "A test service.", _body)
    res = runner.invoke(app, ["--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0
    for flag in ("--profile", "--vehicle", "--mode", "--connect", "--listen", "--log-level",
                 "--set", "--connect-timeout"):
        assert flag in res.output
    assert runner.invoke(app, []).exit_code == 0 and calls[0]["profile"] == "sim"


def test_help_shows_both_kinds_of_options() -> None:
    app = service_app("thing", "A test service.", _body, _options)
    res = runner.invoke(app, ["--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0
    assert "--speed" in res.output and "--fresh" in res.output and "--profile" in res.output


def test_not_built_exits_3(calls: list[dict[str, Any]]) -> None:
    app = service_app("ghost", "Not here.", None, not_built="no services/ghost/cli.py")
    res = runner.invoke(app, ["--profile", "sim", "--connect", "tcp/127.0.0.1:1"])
    assert res.exit_code == cli.NOT_BUILT == 3
    assert "not built yet" in res.output and not calls


def test_option_names_cannot_shadow_common_ones() -> None:
    def bad(profile: Annotated[str, typer.Option("--prof")] = "x") -> dict[str, Any]:
        return {}

    with pytest.raises(TypeError, match="clashes"):
        service_app("thing", "x", _body, bad)
