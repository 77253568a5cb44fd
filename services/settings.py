"""Every service's settings, declared once: each field is a flag (`--kebab-name`, nested as `--group.name`) and an
environment variable (`TWINLOOP_UPPER_NAME`, nested as `TWINLOOP_GROUP__NAME`) with one type, default and help
text, so a compose file's environment and a command line cannot drift apart. A flag wins over the environment,
the environment over the default. The relations between a service's timeouts are checked where it is declared
(a model validator), so a service refuses to start with settings that contradict each other, with a clear error
that names the first relation broken and a non-zero exit."""

from __future__ import annotations

import sys
from typing import Annotated, ClassVar, Literal, Self

from pydantic import BaseModel, ConfigDict, NonNegativeFloat, PositiveFloat, ValidationError, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict, SettingsError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"  # a router on this machine (the launcher's, or `zenohd` by hand)
# read by every process outside its settings (services.common, twinloop.mobility, services.healthcheck): the
# Zenoh credentials (kept out of settings objects that get logged), readiness and the cache
PROCESS_VARIABLES = frozenset({
    "TWINLOOP_ZENOH_USER", "TWINLOOP_ZENOH_PASSWORD", "TWINLOOP_ZENOH_PASSWORD_FILE", "TWINLOOP_ZENOH_CA_FILE",
    "TWINLOOP_ZENOH_KEY_FILE", "TWINLOOP_ZENOH_CERT_FILE", "TWINLOOP_ZENOH_RSU_PASSWORDS_FILE", "TWINLOOP_READY_FILE",
    "TWINLOOP_HEALTHY_WITHIN_S", "TWINLOOP_CACHE",
})
# a comma-separated list in the environment (TWINLOOP_ALLOWED_HOSTS=a,b), a repeated flag on the command line
CommaList = Annotated[tuple[str, ...], NoDecode]


class Group(BaseModel):
    """A service's settings of one part (the PT's side timeouts, its placement): `--group.name` and
    `TWINLOOP_GROUP__NAME`."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True)


class RouterLink(Group):
    """How a service rides out its router's absence (`--router.NAME`, `TWINLOOP_ROUTER__NAME`; the states are
    services.link.RouterWatch's)."""

    connect_s: PositiveFloat = 60.0
    """the router must take the first connection by then (compose starts services in any order)"""
    wait_s: PositiveFloat = 120.0
    """a router gone mid-run must be back by then, or the call that waits on it fails (RouterLost)"""
    settle_s: NonNegativeFloat = 0.5
    """after a request came back unanswered: time for a router that just died to show as gone"""
    peers_back_s: PositiveFloat = 15.0
    """after the router's return: the other services have this long to reconnect and declare their keys again"""

    @model_validator(mode="after")
    def _relations(self) -> Self:
        if self.settle_s >= self.peers_back_s:
            raise ValueError("settle_s must be shorter than peers_back_s (a request retried within the peers' "
                             "return must first see whether the router is there)")
        return self


class ServiceSettings(BaseSettings):
    """What every service is told: where the router is, its deployment, how it logs, how it rides out its router's
    absence and when it gives itself up as stuck."""

    model_config = SettingsConfigDict(env_prefix="TWINLOOP_", env_nested_delimiter="__", cli_kebab_case=True,
                                      cli_implicit_flags=True, cli_avoid_json=True, env_ignore_empty=True, frozen=True,
                                      extra="forbid", use_attribute_docstrings=True,
                                      nested_model_default_partial_update=True)
    prog: ClassVar[str] = "service"

    zenoh: str = DEFAULT_ENDPOINT
    """Zenoh router endpoint(s), comma-separated"""
    deployment: str = "default"
    """the key-space segment under twinloop/"""
    log: str = "INFO"
    """the log level"""
    log_format: Literal["text", "json"] = "text"
    """text (readable) or json: one object a line"""
    router: RouterLink = RouterLink()
    stall_exit_s: NonNegativeFloat = 0.0
    """a service that made no progress this long exits with code 3, so that its restart policy restarts it (0: never)"""

    @classmethod
    def variables(cls) -> frozenset[str]:
        """Every TWINLOOP_ variable these settings read (a group's fields as TWINLOOP_GROUP__NAME)."""
        names = set()
        for name, field in cls.model_fields.items():
            group = field.annotation if isinstance(field.annotation, type) and issubclass(field.annotation, Group) \
                else None
            names |= {f"{name}__{sub}" for sub in group.model_fields} if group else {name}
        return frozenset(f"TWINLOOP_{n.upper()}" for n in names)

    @classmethod
    def parse(cls, argv: list[str] | None = None) -> Self:
        """From the command line (argv, else sys.argv's), the environment and the defaults. Bad input, or
        settings whose relations are broken, end the process with the reason (exit 2), never a traceback."""
        args = sys.argv[1:] if argv is None else list(argv)
        try:
            return cls(_cli_parse_args=args, _cli_prog_name=cls.prog)
        except (ValidationError, SettingsError) as exc:  # as argparse reports its own errors
            print(f"{cls.prog}: error: {describe(exc)}", file=sys.stderr)
            raise SystemExit(2) from None


def comma_list(value: object) -> object:
    """A comma-separated string (the environment's form) as a tuple, blanks left out; anything else unchanged."""
    if isinstance(value, str):
        return tuple(v.strip() for v in value.split(",") if v.strip())
    return value


def describe(exc: ValidationError | SettingsError) -> str:
    """One line per broken field or relation, as a person reads it."""
    if isinstance(exc, SettingsError):
        return str(exc)
    return "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'settings'}: {e['msg'].removeprefix('Value error, ')}"
                     for e in exc.errors())
