"""services/settings.py: one declaration gives every service its flags and its environment, and compose.yaml
configures each service only through what its settings declare (so the two cannot drift apart)."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import ClassVar

import pytest
import yaml
from pydantic import field_validator

from services.digital_twin.service import TwinSettings
from services.echo import EchoSettings
from services.orchestrator.settings import OrchestratorSettings
from services.pt_simulator.service import PtSettings
from services.rsu_server.service import RsuSettings
from services.settings import PROCESS_VARIABLES, CommaList, Group, ServiceSettings, comma_list
from services.vehicle_agent.service import HostSettings

ROOT = Path(__file__).resolve().parents[2]
SETTINGS = {"pt_simulator": PtSettings, "vehicle_agent": HostSettings, "rsu_server": RsuSettings,
            "digital_twin": TwinSettings, "orchestrator": OrchestratorSettings}


class Part(Group):
    wait_s: float = 1.0
    """a nested one"""


class Example(ServiceSettings):
    prog: ClassVar[str] = "example"
    count: int = 3
    """how many"""
    names: CommaList = ()
    part: Part = Part()
    on: bool = False

    @field_validator("names", mode="before")
    @classmethod
    def _split(cls, value: object) -> object:
        return comma_list(value)


def test_a_field_is_a_flag_and_a_variable_and_the_flag_wins(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in [n for n in os.environ if n.startswith("TWINLOOP_")]:
        monkeypatch.delenv(name)
    assert Example.parse([]) == Example()
    monkeypatch.setenv("TWINLOOP_COUNT", "5")
    monkeypatch.setenv("TWINLOOP_PART__WAIT_S", "2.5")
    monkeypatch.setenv("TWINLOOP_ON", "")  # empty: as if unset (compose's ${X:-})
    s = Example.parse(["--zenoh", "tcp/r:1", "--on"])
    assert (s.count, s.part.wait_s, s.on, s.zenoh) == (5, 2.5, True, "tcp/r:1")
    assert Example.parse(["--count", "7", "--part.wait-s", "4"]).count == 7
    assert Example.parse(["--names", "a", "--names", "b"]).names == ("a", "b")
    monkeypatch.setenv("TWINLOOP_NAMES", "x, y,")
    assert Example.parse([]).names == ("x", "y")
    assert Example.variables() >= {"TWINLOOP_COUNT", "TWINLOOP_PART__WAIT_S", "TWINLOOP_ZENOH", "TWINLOOP_LOG"}


@pytest.mark.parametrize("argv", [["--count", "many"], ["--nope", "1"], ["--log-format", "xml"]])
def test_bad_input_is_a_usage_error_never_a_traceback(argv: list[str], capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as exit_:
        Example.parse(argv)
    assert exit_.value.code == 2 and capsys.readouterr().err.startswith("usage:" if argv[0] == "--nope" else "example:")


def test_every_service_refuses_broken_relations_before_it_starts(capsys: pytest.CaptureFixture) -> None:
    for settings, argv, why in ((OrchestratorSettings, ["--lease-s", "2"], "three renewals"),
                                (PtSettings, ["--sides.rsu-restore-s", "31"], "must fit"),
                                (RsuSettings, [], "exactly one of"),
                                (HostSettings, ["--host-id", "a b"], "pattern"),
                                (TwinSettings, ["--agent-window", "0"], "greater than or equal to 1"),
                                (EchoSettings, [], "index")):
        with pytest.raises(SystemExit):
            settings.parse(argv)
        assert why in capsys.readouterr().err, settings


def _interpolated(value: str) -> str:
    """compose's ${NAME:-default} as its default."""
    return re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", value)


def test_compose_configures_each_service_only_through_its_settings() -> None:
    """Every flag of a compose service's command parses with that service's settings, and every TWINLOOP_ variable
    its environment sets is one its settings read (or one every process reads: PROCESS_VARIABLES)."""
    compose = yaml.safe_load((ROOT / "compose.yaml").read_text())
    for name, settings in SETTINGS.items():
        service = compose["services"][name]
        command = [_interpolated(a) for a in service["command"]]
        assert command[0] == f"services.{name}"
        parsed = settings.parse(command[1:] if name != "orchestrator" else [*command[1:], "--host", "127.0.0.1"])
        assert parsed.deployment == "default"
        variables = {k for k in service["environment"] if k.startswith("TWINLOOP_")}
        unknown = variables - settings.variables() - PROCESS_VARIABLES
        assert not unknown, (name, unknown)
