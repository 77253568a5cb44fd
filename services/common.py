"""What every service shares: the Zenoh session (explicit endpoints, no multicast), a serial worker that
keeps heavy work out of Zenoh's callback threads, typed request/reply, and clean shutdown on SIGTERM."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TypeVar

import zenoh
import zenoh.ext
from pydantic import BaseModel

from proto import Keys, ProtoError, RejectCounter, decode, encode
from proto.acl import LINK
from proto.codec import AGENT_BLOB_BYTES
from services.link import RouterWatch
from services.settings import RouterLink, ServiceSettings
from twinloop.errors import InputError
from twinloop.scenario import Scenario, ScenarioError

log = logging.getLogger("twinloop.services")
M = TypeVar("M", bound=BaseModel)
# whom a collection takes replies from: a name (`Repliers`), a function giving each reply's name, or anyone
Replier = str | Callable[[zenoh.Reply], str | None] | None
REJECTED = "rejected: "  # how an error reply to a malformed request begins (Service._answer)
CLAIMED_NAMES_MAX = 4096  # names with a standing claim: far more hosts and RSUs than any deployment has
CLAIMS_PER_NAME_MAX = 8  # sessions claiming one name at once (a restarted service's new one waits behind the old)
# names one session claims at once: a host or an RSU process claims its own one; a flood from one session past this
# is refused, so that it cannot fill CLAIMED_NAMES_MAX and lock out the claim of a host that joins after it
CLAIMS_PER_SESSION_MAX = 4
UNEXPECTED_REPLIER = "unexpected replier"  # the reason a reply from a session that does not answer for a name is dropped


LOG_FORMATS = ("text", "json")
LOG_CONTEXT: dict[str, str] = {}  # fields every JSON line of this process carries once known (the run id)
LOG_IDS = ("vid", "host", "rsu", "job")  # a log call's `extra=` ids, as JSON fields where they apply


class JsonLogFormatter(logging.Formatter):
    """One JSON object a line: time (UTC), level, service, run id, logger, message, and the ids in LOG_IDS."""

    def __init__(self, service: str):
        super().__init__()
        self.service = service

    def format(self, record: logging.LogRecord) -> str:
        line = {"time": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds"),
                "level": record.levelname, "service": self.service, **LOG_CONTEXT, "logger": record.name,
                "message": record.getMessage()}
        line.update({k: getattr(record, k) for k in LOG_IDS if getattr(record, k, None) is not None})
        if record.exc_info:
            line["exception"] = self.formatException(record.exc_info)
        return json.dumps(line, default=str)


def setup_logging(level: str, name: str, fmt: str = "text") -> None:
    if fmt not in LOG_FORMATS:
        raise ValueError(f"log format {fmt!r}: one of {', '.join(LOG_FORMATS)}")
    handler = logging.StreamHandler()
    handler.setFormatter(JsonLogFormatter(name) if fmt == "json"
                         else logging.Formatter(f"%(asctime)s {name} %(levelname)s %(message)s"))
    logging.basicConfig(level=level.upper(), handlers=[handler])
    init_zenoh_log()


def set_log_context(**fields: str) -> None:
    LOG_CONTEXT.update(fields)


def init_zenoh_log() -> None:
    """Zenoh's own errors (a transport it closes, a push it cannot make) into this process's output, plain
    text; RUST_LOG overrides the level. Without this the Zenoh runtime is silent when it wedges."""
    os.environ.setdefault("NO_COLOR", "1")
    zenoh.init_log_from_env_or("error")


# Zenoh's own bound on one message (default 1 GiB): the largest payload any key carries, an agent's whole state,
# with room for its envelope; every payload is bounded again per message type before it is unpacked
MAX_WIRE_BYTES = AGENT_BLOB_BYTES + 2**20


@dataclass(frozen=True)
class Credentials:
    """A service's Zenoh identity (transport.auth.usrpwd): the username is its role in proto.acl's rules; on a
    `tls/` endpoint, `ca_file` is the certificate authority the router's certificate must come from, and
    `key_file`/`certificate_file` the service's own certificate (mutual TLS: its common name is the role)."""

    user: str
    password: str
    ca_file: str | None = None
    key_file: str | None = None
    certificate_file: str | None = None

    @classmethod
    def from_env(cls) -> Credentials | None:
        """TWINLOOP_ZENOH_USER with TWINLOOP_ZENOH_PASSWORD_FILE (a compose secret) or TWINLOOP_ZENOH_PASSWORD, and
        for TLS TWINLOOP_ZENOH_CA_FILE, TWINLOOP_ZENOH_KEY_FILE and TWINLOOP_ZENOH_CERT_FILE; None when no user is
        set (a router without authentication)."""
        user = os.environ.get("TWINLOOP_ZENOH_USER")
        if not user:
            return None
        path = os.environ.get("TWINLOOP_ZENOH_PASSWORD_FILE")
        password = Path(path).read_text().strip() if path else os.environ.get("TWINLOOP_ZENOH_PASSWORD", "")
        if not password:
            raise SystemExit(f"TWINLOOP_ZENOH_USER={user} needs TWINLOOP_ZENOH_PASSWORD_FILE or _PASSWORD")
        key, certificate = os.environ.get("TWINLOOP_ZENOH_KEY_FILE") or None, os.environ.get("TWINLOOP_ZENOH_CERT_FILE") or None
        if (key is None) != (certificate is None):
            raise SystemExit("TWINLOOP_ZENOH_KEY_FILE and TWINLOOP_ZENOH_CERT_FILE go together")
        return cls(user, password, os.environ.get("TWINLOOP_ZENOH_CA_FILE") or None, key, certificate)


@dataclass(frozen=True)
class RouterTls:
    """The router's key and certificate, and the authority its clients' certificates must come from (mutual TLS)."""

    key_file: str
    certificate_file: str
    client_ca_file: str


@dataclass(frozen=True)
class RouterSecurity:
    """What a router checks: the users allowed in (a file of `user:password` lines) and their access rules
    (proto.acl.router_access_control), default deny; with `tls`, it speaks nothing but TLS and lets in only
    clients with a certificate of its authority, and with `link_password` it can open a link to another site's
    router (its own certificate and that password; the other router checks both)."""

    users_file: str
    access_control: dict
    tls: RouterTls | None = None
    link_password: str | None = None  # with tls: the router links to another site's router (-e) as proto.acl.LINK


def zenoh_config(mode: str, endpoints: Iterable[str], listen: bool = False, credentials: Credentials | None = None,
                 security: RouterSecurity | None = None) -> zenoh.Config:
    return zenoh.Config.from_json5(json.dumps(config_dict(mode, endpoints, listen, credentials, security)))


def router_config(endpoints: Iterable[str], security: RouterSecurity | None = None) -> dict:
    """A router's whole configuration (for zenohd's or the project router's `-c FILE`)."""
    return config_dict("router", endpoints, True, None, security)


def config_dict(mode: str, endpoints: Iterable[str], listen: bool, credentials: Credentials | None,
                security: RouterSecurity | None) -> dict:
    cfg: dict = {
        "mode": mode,
        # multicast scouting does not cross Docker networks and is flaky in CI: endpoints are explicit
        "scouting": {"multicast": {"enabled": False}},
        ("listen" if listen else "connect"): {"endpoints": list(endpoints)},
        "transport": {"link": {"rx": {"max_message_size": MAX_WIRE_BYTES}}},
    }
    if credentials is not None:
        cfg["transport"]["auth"] = {"usrpwd": {"user": credentials.user, "password": credentials.password}}
        if credentials.ca_file:
            cfg["transport"]["link"]["tls"] = {"root_ca_certificate": credentials.ca_file}
        if credentials.certificate_file:
            cfg["transport"]["link"].setdefault("tls", {}).update({
                "enable_mtls": True, "connect_private_key": credentials.key_file,
                "connect_certificate": credentials.certificate_file})
    if security is not None:
        cfg["transport"]["auth"] = {"usrpwd": {"dictionary_file": security.users_file}}
        cfg["access_control"] = security.access_control
        if security.tls is not None:
            cfg["transport"]["link"]["protocols"] = ["tls"]
            cfg["transport"]["link"]["tls"] = {
                "listen_private_key": security.tls.key_file, "listen_certificate": security.tls.certificate_file,
                "root_ca_certificate": security.tls.client_ca_file, "enable_mtls": True}
            if security.link_password is not None:
                cfg["transport"]["auth"]["usrpwd"].update(user=LINK, password=security.link_password)
                cfg["transport"]["link"]["tls"].update(connect_private_key=security.tls.key_file,
                                                       connect_certificate=security.tls.certificate_file)
    return cfg


def open_session(connect: str, timeout_s: float, credentials: Credentials | None = None) -> zenoh.Session:
    """A client session to the router; waits (bounded: `RouterLink.connect_s`) until the router is reachable, so
    services may start before it (compose starts them in any order)."""
    endpoints = [e.strip() for e in connect.split(",") if e.strip()]
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return zenoh.open(zenoh_config("client", endpoints, credentials=credentials))
        except Exception as exc:  # router not up yet (or these credentials refused)
            if time.monotonic() > deadline:
                raise RuntimeError(f"cannot reach the Zenoh router at {connect} after {timeout_s:.0f} s: {exc}") from exc
            time.sleep(0.2)


def open_router(listen: str | list[str], security: RouterSecurity | None = None,
                connect: list[str] | None = None) -> zenoh.Session:
    """An embedded Zenoh router (a Python session in router mode routes between clients), linked to the routers
    at `connect`."""
    init_zenoh_log()
    config = config_dict("router", [listen] if isinstance(listen, str) else listen, True, None, security)
    if connect:
        config["connect"] = {"endpoints": connect}
    return zenoh.open(zenoh.Config.from_json5(json.dumps(config)))


HISTORY_HEARTBEAT_S = 1.0  # a history publisher tells its last sample this often (a lost last sample is recovered)
HEARTBEAT = object()  # the worker's queue item that proves the worker is not stuck
HEARTBEAT_S = 2.0
STALLED_EXIT_CODE = 3


def replier_of(reply: zenoh.Reply) -> str | None:
    """The zid of the session that sent a reply (Zenoh sets it; a client cannot)."""
    return None if reply.replier_id is None else str(reply.replier_id.zid)


class Repliers:
    """Replies only from whom you asked. Every vehicle host connects with the `host` role's credentials and every
    RSU with the `rsu` role's, so the router's access rules cannot tell one host from another: below the role, a
    service is its Zenoh session (its zid, which Zenoh sets on every reply). Each name a service is asked under
    (a host's or an RSU's key prefix, an agent's state key) is bound to one session: the one whose claim token
    (`Service.claim`) came first and stands, or the one the PT names (the twin learns every agent's and RSU's
    session from the PT's snapshot), or, for a name nobody claimed, the one that alone answered for it. A reply
    from any other session is counted under its key and dropped; the collection goes on."""

    def __init__(self, rejects: RejectCounter):
        self.rejects = rejects
        self._sessions: dict[str, str] = {}
        self._claims: dict[str, list[str]] = {}  # name -> the sessions claiming it, oldest first
        self._names_of: Counter[str] = Counter()  # session -> names it claims in _claims (bounded by _claims)
        self._lock = threading.Lock()

    def session_of(self, name: str) -> str | None:
        with self._lock:
            return self._sessions.get(name)

    def bound(self, prefix: str) -> dict[str, str]:
        """{name: zid} of every bound name that starts with `prefix`."""
        with self._lock:
            return {n: z for n, z in self._sessions.items() if n.startswith(prefix)}

    def told(self, sessions: dict[str, str], prefix: str) -> None:
        """Replace every binding under `prefix` with `sessions` (what the PT says answers for what)."""
        with self._lock:
            self._sessions = {n: z for n, z in self._sessions.items() if not n.startswith(prefix)} | sessions

    def claimed(self, key: str, name: str, zid: str, present: bool) -> None:
        """A claim token (`key`) of session `zid` for `name` appeared or went. The oldest standing claim holds the
        name; a second session's claim is counted and waits (a restarted service's new session takes the name
        when its old session's claim goes). At most CLAIMED_NAMES_MAX names, CLAIMS_PER_NAME_MAX waiting sessions
        a name and CLAIMS_PER_SESSION_MAX names a session are kept: claims past any are counted and ignored (a
        flood of invented claims)."""
        with self._lock:
            known = self._claims.get(name, [])
            refused = present and zid not in known and (
                len(known) >= CLAIMS_PER_NAME_MAX or self._names_of[zid] >= CLAIMS_PER_SESSION_MAX
                or (not known and len(self._claims) >= CLAIMED_NAMES_MAX))
            if not refused and (zid in known) != present:
                self._names_of[zid] += 1 if present else -1
                if self._names_of[zid] <= 0:
                    del self._names_of[zid]
            claims = [z for z in known if z != zid] + ([zid] if present else [])
            if not refused:
                self._bind_claims(name, claims)
        if refused:
            self.rejects.reject(key, f"claim: past the bounds ({CLAIMED_NAMES_MAX} names, {CLAIMS_PER_NAME_MAX} "
                                f"sessions a name, {CLAIMS_PER_SESSION_MAX} names a session): ignored")
        elif present and claims[0] != zid:
            self.rejects.reject(key, f"{UNEXPECTED_REPLIER}: session {zid} claims {name}, held by {claims[0]}")

    def _bind_claims(self, name: str, claims: list[str]) -> None:
        """`name`'s standing claims, oldest first (under the lock): the oldest answers for it."""
        if claims:
            self._claims[name] = claims
            self._sessions[name] = claims[0]
        else:
            self._claims.pop(name, None)
            self._sessions.pop(name, None)

    def sift(self, key: str, replies: list, name_of: Callable[[zenoh.Reply], str | None]) -> list:
        """The replies each sent by its name's session, in their order; `name_of(reply)` is the name a reply
        answers for (None for an error reply to a wildcard query: it is taken from any bound session). A name
        nobody claimed is bound to the one session that answered for it; answered by two, it takes neither."""
        names = [name_of(r) for r in replies]
        with self._lock:
            for name in set(names) - {None} - set(self._sessions):
                answering = {replier_of(r) for r, n in zip(replies, names, strict=True) if n == name}
                if len(answering) == 1 and None not in answering:
                    self._sessions[name] = answering.pop()
            sessions = dict(self._sessions)
        known = set(sessions.values())
        out = []
        for reply, name in zip(replies, names, strict=True):
            zid = replier_of(reply)
            if (zid in known) if name is None else (zid == sessions.get(name)):
                out.append(reply)
            else:
                self.rejects.reject(key, f"{UNEXPECTED_REPLIER}: session {zid} does not answer for {name or key}")
        return out


class Service:
    """A service's Zenoh side: queryables whose handlers run one at a time on a worker thread, typed
    replies, per-key reject counters, and a stop event set by SIGTERM/SIGINT."""

    def __init__(self, name: str, connect: str, deployment: str, credentials: Credentials | None = None,
                 link: RouterLink | None = None, stall_exit_s: float = 0.0):
        self.name = name
        self.keys = Keys(deployment)
        self.link = link or RouterLink()
        self.stall_exit_s = stall_exit_s  # ServiceSettings.stall_exit_s
        self.router = RouterWatch(self.link)
        self.session = open_session(connect, self.link.connect_s, credentials or Credentials.from_env())
        self.rejects = RejectCounter(name)
        self.repliers = Repliers(self.rejects)
        self.stop = threading.Event()
        self._inbox: queue.Queue = queue.Queue()
        self._entities: list = []
        self._ready_file = os.environ.get("TWINLOOP_READY_FILE")
        self._last_beat = time.monotonic()
        self._beat_written = 0.0  # time.monotonic() of the last write of the ready file
        self._closing = threading.Event()
        self._worker = threading.Thread(target=self._work, name=f"{name}-worker", daemon=True)
        self._worker.start()

    @classmethod
    def of(cls, name: str, settings: ServiceSettings) -> Service:
        """The service `name` as its settings say (router, deployment, the router's timeouts, the watchdog)."""
        return cls(name, settings.zenoh, settings.deployment, link=settings.router,
                   stall_exit_s=settings.stall_exit_s)

    # -- serving ---------------------------------------------------------------------------------
    def serve(self, key: str, handler: Callable[[zenoh.Query], bytes | None], inline: bool = False) -> None:
        """Answer queries on `key` with handler(query) -> reply payload. The Zenoh callback only enqueues
        (never blocks); `inline` handlers are trivial reads answered on the callback thread."""
        self._entities.append(self.declare(key, handler, inline))

    def declare(self, key: str, handler: Callable[[zenoh.Query], bytes | None], inline: bool = False):
        """As serve(), returning the queryable (the caller undeclares it)."""

        # replies carry the queryable's own key, so a wildcard query (agent/*/state) tells who answered
        reply_key = None if "*" in key else key

        def callback(query: zenoh.Query) -> None:
            if inline:
                self._answer(query, handler, reply_key)
            else:
                self._inbox.put((query, handler, reply_key))

        return self.session.declare_queryable(key, callback)

    def _answer(self, query: zenoh.Query, handler, reply_key: str | None = None) -> None:
        try:
            out = handler(query)
            if out is not None:
                query.reply(reply_key or query.key_expr, out)
        except InputError as exc:  # refused as malformed (a ProtoError too): nothing changed
            self.rejects.reject(str(query.key_expr), str(exc))
            query.reply_err(f"{REJECTED}{exc}".encode())
        except Exception as exc:
            log.exception("%s: handler for %s failed", self.name, query.key_expr)
            query.reply_err(f"error: {exc!r}".encode())
        finally:
            query.drop()

    def _work(self) -> None:
        while True:
            item = self._inbox.get()
            if item is None:
                return
            if item is HEARTBEAT:
                self.beat()
                continue
            self._answer(*item)

    def subscribe(self, key: str, callback: Callable[[zenoh.Sample], None], history: bool = False) -> None:
        """history: also get what a history publisher (`publisher(..., history=N)`) published before this
        subscriber existed, and the samples it missed since (Zenoh's advanced pub/sub: cache, heartbeat)."""
        if not history:
            self._entities.append(self.session.declare_subscriber(key, callback))
            return
        self._entities.append(zenoh.ext.declare_advanced_subscriber(
            self.session, key, callback, history=zenoh.ext.HistoryConfig(detect_late_publishers=True),
            recovery=zenoh.ext.RecoveryConfig(periodic_queries=None, heartbeat=True)))

    def watch_alive(self, key: str, callback: Callable[[bool], None]) -> None:
        """callback(True) when a liveliness token on `key` appears (also one there already), callback(False) when
        it goes: its process closed, or the router lost it (a killed process: after the session lease)."""
        self.watch_tokens(key, lambda _key, alive: callback(alive))

    def watch_tokens(self, pattern: str, callback: Callable[[str, bool], None]) -> None:
        """As watch_alive, for every token matching `pattern`: callback(its key, whether it is there)."""
        self._entities.append(self.session.liveliness().declare_subscriber(
            pattern, lambda sample: callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT),
            history=True))

    def token(self, key: str) -> None:
        self._entities.append(self.session.liveliness().declare_token(key))

    def claim(self, role: str, name: str) -> None:
        """Claim to answer for host/<name> or rsu/<name> (`Repliers`): declared before the service's presence
        token, so that whoever hears of it knows its session first."""
        self.token(self.keys.claim(role, name, str(self.session.info.zid())))

    def watch_claims(self, role: str) -> None:
        """Bind each host's or RSU's name to the session that claims it (`Repliers.claimed`)."""
        def heard(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                name, zid = self.keys.claimed(key)
            except ValueError as exc:  # a claim token declared with a wildcard, say: counted, never raised
                self.rejects.reject(key, f"claim: {exc}")
                return
            self.repliers.claimed(key, name, zid, sample.kind == zenoh.SampleKind.PUT)

        self._entities.append(self.session.liveliness().declare_subscriber(self.keys.claims(role), heard,
                                                                           history=True))

    def publisher(self, key: str, history: int = 0, droppable: bool = False):
        """history > 0: keep the last `history` samples for subscribers that come late or missed some (a
        restarted orchestrator recovers the ticks published while it was down). droppable: a sample that
        cannot be sent at once is dropped (monitoring), instead of blocking the publisher until it can."""
        if history > 0:
            pub = zenoh.ext.declare_advanced_publisher(
                self.session, key, congestion_control=zenoh.CongestionControl.BLOCK,
                cache=zenoh.ext.CacheConfig(history), publisher_detection=True,
                sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=HISTORY_HEARTBEAT_S,
                                                                    sporadic_heartbeat=None))
        else:
            pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP if droppable
                                                 else zenoh.CongestionControl.BLOCK)
        self._entities.append(pub)
        return pub

    # -- the router --------------------------------------------------------------------------------
    def router_connected(self) -> bool:
        return bool(list(self.session.info.routers_zid()))

    def ride_out_router_outage(self, settle: bool = True) -> None:
        """If this session lost its router (restarted, or the link cut), wait until Zenoh has reconnected it
        (its own retry; declarations come back with it); raises RouterLost once it has been gone
        `RouterLink.wait_s` (`RouterWatch`). `settle` (after a request came back unanswered) first lets a router
        that just died show as gone."""
        if settle:
            self.stop.wait(self.link.settle_s)
        state = self.router.look(self.router_connected(), time.monotonic())
        if state == "gone":
            log.warning("%s: the Zenoh router is gone: waiting up to %g s for it", self.name, self.link.wait_s)
        while state == "gone":
            if self.stop.wait(0.1):
                raise RemoteError("stopping")
            state = self.router.look(self.router_connected(), time.monotonic())
            if state == "back":
                log.warning("%s: the router is back after %.1f s", self.name, self.router.last_outage_s)
        if state == "lost":
            raise RouterLost(f"{self.name}: no Zenoh router for {self.link.wait_s:g} s")

    def retry_while_peers_return(self, attempt: Callable[[], bool]) -> None:
        """After a request came back unanswered: ride out a router outage, call attempt() (True: everything
        answered) once more, and while the router is `back` (within `RouterLink.peers_back_s` of its return)
        again every 0.2 s, while the other services' sessions reconnect and declare their keys again."""
        self.ride_out_router_outage()
        while not attempt() and not self.stop.is_set() \
                and self.router.look(self.router_connected(), time.monotonic()) == "back":
            self.stop.wait(0.2)

    # -- calling ---------------------------------------------------------------------------------
    def request(self, key: str, msg: BaseModel | bytes | None, reply_type: type[M] | None,
                timeout: float = 30.0, replier: Replier = None) -> list[M] | list[bytes]:
        """Query `key` (wildcards allowed) and decode every reply; errors and bad replies raise."""
        return self.collect(key, self.start_request(key, msg, timeout), reply_type, replier)

    def start_request(self, key: str, msg: BaseModel | bytes | None, timeout: float = 30.0):
        """Send a query now, collect later (several in flight at once)."""
        payload = msg if isinstance(msg, bytes | None) else encode(msg)
        # ALL: a wildcard key (rsu/*/status, agent/*/state) must reach every matching queryable
        return self.session.get(key, payload=payload, timeout=timeout, target=zenoh.QueryTarget.ALL,
                                consolidation=zenoh.ConsolidationMode.NONE)

    def collect(self, key: str, replies, reply_type: type[M] | None, replier: Replier = None) -> list:
        """Every reply, decoded. An error reply raises RemoteError (Rejected when the service refused the
        request as malformed); a malformed reply is counted under the replier's key and raises BadReply.
        Both are RemoteErrors: callers that only care handle them as "that service failed". `replier`: the name
        whose session alone may answer (`Repliers`), or a function of the reply giving it; other replies are
        counted and dropped before anything else. A concrete key asked of a name bound to a session is answered
        by that session's first reply, taken as it arrives (`_bound_reply`)."""
        if isinstance(replier, str) and "*" not in key and self.repliers.session_of(replier) is not None:
            replies = self._bound_reply(key, replies, replier)
        elif replier is not None:
            replies = self.repliers.sift(key, list(replies), replier if callable(replier) else lambda _r: replier)
        out = []
        for reply in replies:
            if reply.ok is None:
                text = reply.err.payload.to_bytes().decode(errors="replace")
                raise (Rejected if text.startswith(REJECTED) else RemoteError)(f"{key}: {text}")
            data = reply.ok.payload.to_bytes()
            if reply_type is None:
                out.append(data)
                continue
            try:
                out.append(decode(data, reply_type))
            except ProtoError as exc:
                self.bad_reply(str(reply.ok.key_expr), exc)
        return out

    def _bound_reply(self, key: str, replies, name: str) -> list:
        """The first reply of the session `name` is bound to, as soon as it arrives: the request ends there. Every
        other session's reply until then is counted and dropped as it arrives, never buffered, so one that holds
        the query without answering (a second holder of the role, serving a wildcard) makes no request wait out
        its timeout. The binding is read at each reply: a restarted service's new session may take the name while
        the request is in flight (its old claim lapsing), and then its reply is the one. A name that loses its
        binding meanwhile falls back to the lone-answer rule over the replies still to come. [] when the bound
        session did not answer in time."""
        for reply in replies:
            zid = self.repliers.session_of(name)
            if zid is None:
                return self.repliers.sift(key, [reply, *replies], lambda _r: name)
            if replier_of(reply) == zid:
                return [reply]
            self.rejects.reject(key, f"{UNEXPECTED_REPLIER}: session {replier_of(reply)} does not answer for {name}")
        return []

    def collect_while(self, key: str, replies, reply_type: type[M] | None, alive: Callable[[], bool],
                      poll_s: float = 0.1) -> list:
        """As collect, for a long query whose replier may die meanwhile: gives up (RemoteError) as soon as
        `alive()` turns false, instead of waiting out the query's timeout."""
        got = []
        while True:
            try:
                reply = replies.try_recv()
            except zenoh.ZError:  # the query is over: every reply is in
                return self.collect(key, got, reply_type)
            if reply is not None:
                got.append(reply)
            elif not alive():
                raise RemoteError(f"{key}: no answer: the replier's liveliness token went while it worked")
            elif self.stop.wait(poll_s):
                raise RemoteError("stopping")

    def bad_reply(self, key: str, exc: ProtoError):
        """Count and log a malformed reply from `key`, then raise BadReply."""
        self.rejects.reject(key, f"reply: {exc}")
        raise BadReply(f"{key}: malformed reply: {exc}") from None

    def wait_alive(self, pattern: str, n: int, timeout: float = 120.0) -> list[str]:
        """Wait until at least n liveliness tokens match `pattern`; return their keys."""
        deadline = time.monotonic() + timeout
        while True:
            keys = sorted(str(r.ok.key_expr) for r in self.session.liveliness().get(pattern, timeout=2) if r.ok)
            if len(keys) >= n or time.monotonic() > deadline:
                if len(keys) < n:
                    raise TimeoutError(f"{self.name}: only {len(keys)}/{n} of {pattern} alive after {timeout:.0f} s")
                return keys
            time.sleep(0.1)

    # -- lifecycle -------------------------------------------------------------------------------
    def ready(self, heartbeat: bool = True) -> None:
        """Serving: write $TWINLOOP_READY_FILE, then keep it fresh while the service makes progress. With
        `heartbeat`, a beat goes through the worker's queue every HEARTBEAT_S, so the file ages while a handler
        is stuck; without, the service calls `beat()` from its own loop (the PT, per tick and while held). The
        containers' health check (`services.healthcheck`) reads the file's age; with `stall_exit_s` set, a
        service whose last beat is older than that exits (code 3) so that its restart policy restarts it."""
        self.beat(force=True)
        stall_s = self.stall_exit_s
        if heartbeat or stall_s > 0:
            threading.Thread(target=self._heartbeat, args=(heartbeat, stall_s), name=f"{self.name}-heartbeat",
                             daemon=True).start()

    def beat(self, force: bool = False) -> None:
        """The service made progress: note it, and refresh the ready file (at most once a second)."""
        now = time.monotonic()
        self._last_beat = now
        if self._ready_file and (force or now - self._beat_written >= 1.0):
            self._beat_written = now
            Path(self._ready_file).write_text(f"{self.name} {os.getpid()}\n")

    def _heartbeat(self, through_worker: bool, stall_s: float) -> None:
        while not self._closing.wait(HEARTBEAT_S):
            if through_worker:
                self._inbox.put(HEARTBEAT)
            if stall_s > 0 and time.monotonic() - self._last_beat > stall_s:
                log.critical("%s: no progress for %.0f s (stall_exit_s %g): exiting so that it is "
                             "restarted", self.name, time.monotonic() - self._last_beat, stall_s)
                os._exit(STALLED_EXIT_CODE)

    def install_signal_handlers(self) -> None:
        def handler(signum, frame):  # noqa: ARG001
            log.info("%s: signal %d, stopping", self.name, signum)
            self.stop.set()

        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)

    def close(self) -> None:
        self._closing.set()
        if self._ready_file:
            Path(self._ready_file).unlink(missing_ok=True)
        self._inbox.put(None)
        self._worker.join(timeout=5)
        for e in reversed(self._entities):
            with contextlib.suppress(Exception):
                e.undeclare()
        self.session.close()


def refuse_unsupported(sc: Scenario) -> None:
    """What the services do not do yet is an error before any process starts, never a silent default."""
    if sc.vehicles.newcomer_init != "cold":
        raise ScenarioError(f"vehicles.newcomer_init={sc.vehicles.newcomer_init} runs in-process only: the "
                            "services' hosts start every agent cold")


class RemoteError(RuntimeError):
    """A service answered a query with an error."""


class RouterLost(RemoteError):
    """This service's Zenoh router did not come back within its bound."""


class Rejected(RemoteError):
    """The service refused the request itself as malformed (its `reply_err` starts with REJECTED)."""


class BadReply(RemoteError):
    """A service answered with a payload that is not the expected message (counted and logged)."""


def run_main(main: Callable[[], int]) -> None:
    """A service's entry point. A crash is logged and ends the process at once: an exception before the
    session is closed must not leave a process (and its container) up but dead."""
    try:
        code = main()
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        if code and not isinstance(exc.code, int):
            print(exc.code, file=sys.stderr)
    except BaseException:
        log.exception("service crashed")
        code = 1
    if code:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(0)


def query_payload(query: zenoh.Query) -> bytes:
    if query.payload is None:
        raise ProtoError("the query carries no payload")
    return query.payload.to_bytes()


def fetch_run_info(svc: Service, timeout: float = 120.0):
    """The run's description from the PT (retries until the PT answers)."""
    from proto.messages import RunInfo

    deadline = time.monotonic() + timeout
    while True:
        if svc.stop.is_set():  # SIGTERM while waiting for the PT
            raise SystemExit(0)
        try:
            infos = svc.request(svc.keys.pt_scenario, None, RunInfo, timeout=2.0)
            if infos:
                set_log_context(run_id=infos[0].run_id)
                return infos[0]
        except RemoteError:
            pass
        if time.monotonic() > deadline:
            raise TimeoutError(f"{svc.name}: no answer on {svc.keys.pt_scenario} after {timeout:.0f} s")
        time.sleep(0.2)
