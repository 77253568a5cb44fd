"""The orchestrator's settings: every timeout of its controller, its status thread and its REST API, each a flag
and a TWINLOOP_ variable (services.settings), and the relations between them checked before it starts."""

from __future__ import annotations

import ipaddress
import sys
from pathlib import Path
from typing import Any, ClassVar, Self

from pydantic import Field, NonNegativeFloat, PositiveFloat, field_validator, model_validator
from pydantic_settings import CliSuppress

from services.settings import CommaList, ServiceSettings, comma_list
from twinloop.methods import parse_method
from twinloop.scenario import ScenarioError

LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1")
MIN_TOKEN_CHARS = 16


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def read_token_file(path: str) -> str:
    """A REST token file's text, stripped (a compose secret); one that cannot be read or is empty is refused
    (ValueError) rather than run unprotected."""
    try:
        value = Path(path).read_text().strip()
    except OSError as exc:
        raise ValueError(f"the REST token file {path}: {exc.strerror}") from None
    if not value:
        raise ValueError(f"the REST token file {path} is empty")
    return value


class OrchestratorSettings(ServiceSettings):
    """Everything the orchestrator is told (services.settings: each a flag and a TWINLOOP_ variable)."""

    prog: ClassVar[str] = "orchestrator"

    method: str = "online"
    """the twin's part of a method of `twinloop experiment` (dt-k1, dt-multi-k2-250, exploit-250, dt-detect, ...;
    online or random: REST triggers only)"""
    host: str = "127.0.0.1"
    """REST bind address (beyond loopback: a token is required)"""
    port: int = Field(8080, ge=0, le=65535)
    """REST port"""
    out: Path | None = None
    """write the run's outputs here when it ends (run.json last)"""
    rest_token_file: str | None = None
    """the REST token, from a file such as a compose secret (else TWINLOOP_REST_TOKEN)"""
    rest_token: CliSuppress[str | None] = None
    """a bearer token every mutating route requires (required beyond loopback); from the environment or the file
    only, never a flag (a command line is visible to every user of the machine)"""
    allowed_hosts: CommaList = ()
    """Host headers answered besides loopback's names (DNS rebinding gets 400); comma-separated in the
    environment, the flag repeatable"""
    pt_timeout_s: PositiveFloat = 20.0
    """one pt/control query (shorter than the lease: a resume in flight lands in its hold)"""
    lease_s: PositiveFloat = 30.0
    """a hold this orchestrator armed lasts this long past its controller's last renewal
    (services.pt_simulator.lease)"""
    lease_renew_s: PositiveFloat = 1.0
    """how often the controller renews the lease (a lease spans several renewals)"""
    fault_at_hold: int = Field(0, ge=0)
    """a deterministic fault point for tests: the controller dies at its n-th hold (0: never)"""
    twin_timeout_s: PositiveFloat = 120.0
    """one twin/* query (a snapshot reads every agent)"""
    twin_wait_s: PositiveFloat = 120.0
    """the twin must be up this soon before the run starts"""
    pt_wait_s: PositiveFloat = 120.0
    """the PT must answer its first control query this soon (it may still be starting)"""
    rsu_count_timeout_s: PositiveFloat = 2.0
    """the liveliness query behind /api/v1/status's RSU count"""
    pt_alive_timeout_s: PositiveFloat = 2.0
    """the liveliness query that confirms a PT gone before it is declared lost"""
    twin_gone_grace_s: PositiveFloat = 2.0
    """a twin call gives up once the twin's token has been gone this long"""
    sync_poll_s: PositiveFloat = 0.05
    """how often the controller looks at the twin's training and its queued jobs"""
    observe_wait_s: PositiveFloat = 10.0
    """detection, lockstep: at a boundary, how long the tick before's metrics may lag"""
    train_deadline_s: PositiveFloat = 1800.0
    """wall seconds a job may train; past it the twin cancels it and it fails"""
    done_wait_s: PositiveFloat = 10.0
    """after the PT's end, how long the last ticks' metrics may still be arriving"""
    shutdown_grace_s: PositiveFloat = 2.0
    """on SIGTERM, how long open requests (a dashboard's stream) may go on"""
    status_refresh_s: PositiveFloat = 0.5
    """how often the status thread asks the PT, the twin and the RSUs' tokens"""
    status_pt_timeout_s: PositiveFloat = 2.0
    """the status thread's question to the PT: a PT busy longer keeps its last answer shown"""
    resume_retry_s: NonNegativeFloat = 1.0
    """a resume that did not reach the PT (a cut link) is asked again this often"""
    whatif_deadline_s: PositiveFloat = 600.0
    """wall seconds a what-if may run at the twin; past it the twin stops it and it fails"""
    whatif_poll_s: PositiveFloat = 0.5
    """how often the what-if thread looks at the twin's what-if (and starts a queued one)"""
    max_queued_jobs: int = Field(32, ge=1)
    """REST and detector jobs waiting for the twin; a trigger past it gets 429"""
    pt_lost_after_s: PositiveFloat = 15.0
    """the PT's token gone this long (a router restart brings it back sooner) ends the run as incomplete; where the
    orchestrator is on another site than the PT, a cut link looks the same: set it longer there"""

    @classmethod
    def parse(cls, argv: list[str] | None = None) -> Self:
        """As every service's (ServiceSettings.parse); a token given as a flag is refused (CliSuppress only hides it
        from --help)."""
        args = sys.argv[1:] if argv is None else list(argv)
        if any(a == "--rest-token" or a.startswith("--rest-token=") for a in args):
            print(f"{cls.prog}: error: --rest-token: a token is never a flag (a command line is visible to every user "
                  "of the machine): use TWINLOOP_REST_TOKEN or --rest-token-file", file=sys.stderr)
            raise SystemExit(2)
        return super().parse(args)

    @model_validator(mode="before")
    @classmethod
    def _token_from_file(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("rest_token_file"):
            data = {**data, "rest_token": read_token_file(data["rest_token_file"])}
        return data

    @field_validator("allowed_hosts", mode="before")
    @classmethod
    def _split(cls, value: object) -> object:
        return comma_list(value)

    @field_validator("method")
    @classmethod
    def _known_method(cls, value: str) -> str:
        try:
            method = parse_method(value)
        except ScenarioError as exc:
            raise ValueError(str(exc)) from None
        if method.offline:
            raise ValueError(f"{method.name}: an offline method never triggers the twin (use online)")
        return method.name

    @field_validator("rest_token")
    @classmethod
    def _long_enough(cls, value: str | None) -> str | None:
        value = (value or "").strip() or None
        if value is not None and len(value) < MIN_TOKEN_CHARS:
            raise ValueError(f"the REST token has {len(value)} characters: at least {MIN_TOKEN_CHARS} are needed")
        return value

    @model_validator(mode="after")
    def _relations(self) -> Self:
        """The relations between the timeouts, and the token a public address needs (the first one broken)."""
        if not self.lease_s >= 3 * self.lease_renew_s:
            raise ValueError(f"the lease ({self.lease_s:g} s) must span at least three renewals "
                             f"({self.lease_renew_s:g} s each)")
        if not self.pt_timeout_s < self.lease_s:
            raise ValueError(f"a pt/control query's timeout ({self.pt_timeout_s:g} s) must be shorter than the lease "
                             f"({self.lease_s:g} s) on the hold it may resume")
        if not self.status_pt_timeout_s <= self.pt_timeout_s:
            raise ValueError(f"the status thread's PT timeout ({self.status_pt_timeout_s:g} s) must be at most a "
                             f"pt/control query's ({self.pt_timeout_s:g} s)")
        if self.rest_token is None and not is_loopback(self.host):
            raise ValueError(f"--host {self.host} reaches beyond loopback: set a REST token (TWINLOOP_REST_TOKEN, or "
                             "--rest-token-file / TWINLOOP_REST_TOKEN_FILE)")
        return self

    @property
    def answered_hosts(self) -> tuple[str, ...]:
        """Every Host header the REST API answers: loopback's names and the allowed ones."""
        return (*LOOPBACK_NAMES, *self.allowed_hosts)
