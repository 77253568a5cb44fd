"""The msgpack envelope and the weight blob.

Envelope: a msgpack map {"v": PROTO_VERSION, "type": <message class name>, "body": <fields>}. `decode`
checks the version, the type and every field; anything wrong raises ProtoError and nothing is applied.

Weight blob (one agent's state as its policy exports it, twinloop.policies): an envelope of type "AgentBlob"
whose body is {"agent", "version", "arch", "tensors": {path: {"dtype", "shape", "data"}}, "scalars": {path: int |
float | str}, "checksum"}. `arch` is the state's signature (`PolicyClass.signature`: the policy and its shapes); a
path names a value of the state, nested maps joined by "/" (D3QN: `online`, `target`, `adam_m`, `adam_v`,
`replay/{s,a,r,s2}`; scalars temperature, updates, adam_step, replay_ptr); checksum = BLAKE2b-128 over the tensor
paths, dtypes, shapes and bytes in sorted path order. The blob checks its own shape; what the values must be is the
policy's `check_state`, which every receiver runs before applying one.
"""

from __future__ import annotations

import hashlib
import logging
import re
import threading
from collections import Counter
from collections.abc import Iterator
from typing import TypeVar

import msgpack
import numpy as np
from pydantic import BaseModel, ValidationError

from proto.keys import key_shape
from proto.messages import MESSAGE_BYTES
from twinloop.errors import InputError

PROTO_VERSION = 12  # 2: RunInfo.run_id, TickMetrics.generated_total (the task ledger); 3: RSU restore and epochs;
# 4: pt/fleet (FleetPositions) and the agent-state counts in TickMetrics (the dashboard); 5: the PT's incarnation
# (resumed from its checkpoint) in Assign, RsuRestore, Held, TickMetrics and ControlReply, Release.keep; 6: the
# sessions that answer for each agent and RSU in WorldSnapshot; 7: RunInfo.time_scale, the `observe` hold (the twin
# protocol's boundaries for detection) and the hold lease (Control `renew`); 8: hold ids (Hold.hold_id, named by
# a resume, renewed by their holder: Control.holder, hold_ids; ControlReply.held_ids); 9: TwinJob.scenarios (what
# a job trained on, run.json's twin record in both engines); 10: policies as plug-ins (RunInfo.policy any registered
# name; AgentBlob paths are the policy's own state, not D3QN's layers); 11: an estimated twin's observations
# (WorldSnapshot.observed) and estimates (TwinJob.estimates, estimate_priors), each job's prediction
# (TwinJob.prediction); 12: what-if queries (twin/whatif, whatif_result, whatif_cancel; TwinStatus.whatif)
AGENT_BLOB_BYTES = 512 * 2**20  # an agent's whole state (nets, Adam, replay), the largest payload of all
_LIMITS = {"max_bin_len": AGENT_BLOB_BYTES, "max_str_len": 2**20, "max_array_len": 2**20, "max_map_len": 2**16}
log = logging.getLogger("twinloop.proto")

M = TypeVar("M", bound=BaseModel)


class ProtoError(InputError):
    """A payload that is not a valid message of the expected type (an input refused before anything changes)."""


def encode(msg: BaseModel) -> bytes:
    return msgpack.packb({"v": PROTO_VERSION, "type": type(msg).__name__, "body": msg.model_dump()},
                         use_bin_type=True)


def _unpack(payload: bytes, expected: str) -> dict:
    try:
        env = msgpack.unpackb(payload, raw=False, **_LIMITS)
    except Exception as exc:
        raise ProtoError(f"not msgpack: {exc}") from None
    if not isinstance(env, dict) or set(env) != {"v", "type", "body"}:
        raise ProtoError("not a twinloop envelope {v, type, body}")
    if env["v"] != PROTO_VERSION:
        raise ProtoError(f"protocol version {env['v']!r}, expected {PROTO_VERSION}")
    if env["type"] != expected:
        raise ProtoError(f"message type {env['type']!r}, expected {expected!r}")
    if not isinstance(env["body"], dict):
        raise ProtoError("body must be a map")
    return env["body"]


def decode(payload: bytes, cls: type[M]) -> M:
    limit = getattr(cls, "max_bytes", MESSAGE_BYTES)
    if len(payload) > limit:  # before unpacking: what it would unpack to is many times its size
        raise ProtoError(f"{cls.__name__}: {len(payload)} bytes, more than its {limit}")
    body = _unpack(payload, cls.__name__)
    try:
        return cls.model_validate(body)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise ProtoError(f"{cls.__name__}.{where}: {first['msg']} ({exc.error_count()} error(s))") from None


REJECT_KEYS_MAX = 64  # distinct keys counted by name: keys invented by a sender (claim tokens) add up by shape
REJECT_SHAPES_MAX = 16  # distinct shapes (proto.keys.key_shape) past REJECT_KEYS_MAX; past both, OTHER
REJECT_REASONS_MAX = 256  # distinct (key, kind of reason) pairs, for the metrics; the rest under (OTHER, OTHER)
OTHER = "other"


class RejectCounter:
    """Per-key counts of rejected payloads, logged with their reason (thread-safe). The keys come from whoever
    sent the payload, so the maps are capped: past REJECT_KEYS_MAX keys a new key is counted under its shape
    (`key_shape`: twinloop/d/claim/host/*/*), past REJECT_SHAPES_MAX shapes under OTHER, and the reasons past
    REJECT_REASONS_MAX pairs under (OTHER, OTHER); every total stays exact. Uncapped, ~65,000 invented keys made
    every message that carries the counts larger than its decoder's limit."""

    def __init__(self, service: str):
        self.service = service
        self.counts: Counter[str] = Counter()
        # per key and kind of reason (the reason's text before its first ':', which names the message or field
        # that failed): few distinct values, unlike the reasons themselves, which carry numbers
        self.by_reason: Counter[tuple[str, str]] = Counter()
        self._lock = threading.Lock()

    def reject(self, key: str, reason: str) -> None:
        kind = reason.split(":", 1)[0].strip()[:60]
        with self._lock:
            counted = self._counted_as(key)
            self.counts[counted] += 1
            pair = (counted, kind)
            if pair not in self.by_reason and len(self.by_reason) >= REJECT_REASONS_MAX:
                pair = (OTHER, OTHER)
            self.by_reason[pair] += 1
            n = self.counts[counted]
        # rate-limited: a flood of bad payloads on one key logs its 1st, 2nd, 4th, 8th, ... at WARNING, the rest
        # at DEBUG (the counts stay exact)
        log.log(logging.WARNING if n & (n - 1) == 0 else logging.DEBUG, "%s rejected a payload on %s (%d so far): %s",
                self.service, key, n, reason)

    def _counted_as(self, key: str) -> str:
        if key in self.counts or len(self.counts) < REJECT_KEYS_MAX:
            return key
        shape = key_shape(key)
        return shape if shape in self.counts or len(self.counts) < REJECT_KEYS_MAX + REJECT_SHAPES_MAX else OTHER

    def total(self) -> int:
        return sum(self.counts.values())

    def reasons(self) -> dict[tuple[str, str], int]:
        with self._lock:
            return dict(self.by_reason)


# ---- weight blob --------------------------------------------------------------------------------
def _tensor(arr: np.ndarray) -> dict:
    arr = np.ascontiguousarray(arr)
    return {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}


def _checksum(tensors: dict[str, dict]) -> bytes:
    h = hashlib.blake2b(digest_size=16)
    for name in sorted(tensors):
        t = tensors[name]
        h.update(name.encode())
        h.update(t["dtype"].encode())
        h.update(repr(tuple(t["shape"])).encode())
        h.update(t["data"])
    return h.digest()


BLOB_PATHS_MAX = 64  # tensors, and scalars, per blob: a policy's state is a handful of named parts
BLOB_DEPTH_MAX = 4  # nested maps per path
BLOB_NAME = re.compile(r"[A-Za-z0-9_.-]{1,64}")


def _flatten(state: dict, prefix: str = "") -> Iterator[tuple[str, object]]:
    for name, value in state.items():
        if not isinstance(name, str) or not BLOB_NAME.fullmatch(name):
            raise ProtoError(f"AgentBlob: state key {name!r} is not a name ([A-Za-z0-9_.-], at most 64)")
        path = f"{prefix}{name}"
        if isinstance(value, dict):
            yield from _flatten(value, f"{path}/")
        else:
            yield path, value


def encode_agent_blob(agent_id: str, version: int, state: dict) -> bytes:
    """Serialise an agent state: its "arch" signature, then every array as a tensor and every number or string
    as a scalar, under its path."""
    tensors: dict[str, dict] = {}
    scalars: dict[str, int | float | str] = {}
    for path, value in _flatten({k: v for k, v in state.items() if k != "arch"}):
        if isinstance(value, np.ndarray):
            tensors[path] = _tensor(value)
        elif isinstance(value, bool | int | float | str | np.generic):
            scalars[path] = value.item() if isinstance(value, np.generic) else value
        else:
            raise ProtoError(f"AgentBlob: {path} is a {type(value).__name__}, not an array, number or string")
    body = {"agent": agent_id, "version": int(version), "arch": str(state["arch"]), "tensors": tensors,
            "scalars": scalars, "checksum": _checksum(tensors)}
    return msgpack.packb({"v": PROTO_VERSION, "type": "AgentBlob", "body": body}, use_bin_type=True)


def _nest(flat: dict[str, object], into: dict) -> None:
    for path, value in flat.items():
        if not isinstance(path, str):
            raise ProtoError(f"AgentBlob: path {path!r} is not a string")
        names = path.split("/")
        if len(names) > BLOB_DEPTH_MAX or not all(BLOB_NAME.fullmatch(n) for n in names):
            raise ProtoError(f"AgentBlob: path {path[:100]!r} is not a path of at most {BLOB_DEPTH_MAX} names")
        node = into
        for name in names[:-1]:
            node = node.setdefault(name, {})
            if not isinstance(node, dict):
                raise ProtoError(f"AgentBlob: path {path!r} goes through a value")
        if names[-1] in node:
            raise ProtoError(f"AgentBlob: path {path!r} is given twice")
        node[names[-1]] = value


def _array(name: str, t: dict) -> np.ndarray:
    dtype = np.dtype(t["dtype"])
    if dtype.kind not in "fiu" or dtype.hasobject:
        raise ProtoError(f"AgentBlob: tensor {name} has dtype {dtype}")
    return np.frombuffer(t["data"], dtype=dtype).reshape(t["shape"]).copy()


def decode_agent_blob(payload: bytes, signature: str, expect_agent: str | None = None) -> tuple[str, int, dict]:
    """Check and rebuild (agent id, version, state) of a blob whose state has `signature`; with `expect_agent`, a
    blob for another agent is refused too. What the values must be is checked by the policy's `check_state`
    before anything is applied."""
    if len(payload) > AGENT_BLOB_BYTES:
        raise ProtoError(f"AgentBlob: {len(payload)} bytes, more than its {AGENT_BLOB_BYTES}")
    body = _unpack(payload, "AgentBlob")
    try:
        agent, version, arch = str(body["agent"]), int(body["version"]), str(body["arch"])
        tensors, scalars, checksum = body["tensors"], body["scalars"], body["checksum"]
    except (KeyError, TypeError, ValueError) as exc:
        raise ProtoError(f"AgentBlob: missing or bad field {exc}") from None
    if expect_agent is not None and agent != expect_agent:
        raise ProtoError(f"AgentBlob: the blob is for agent {agent!r}, not {expect_agent!r}")
    if arch != signature:
        raise ProtoError(f"AgentBlob: architecture {arch!r} != {signature!r}")
    if not isinstance(tensors, dict) or not isinstance(scalars, dict):
        raise ProtoError("AgentBlob: tensors and scalars must be maps")
    if len(tensors) > BLOB_PATHS_MAX or len(scalars) > BLOB_PATHS_MAX:
        raise ProtoError(f"AgentBlob: more than {BLOB_PATHS_MAX} tensors or scalars")
    if bad := [k for k, v in scalars.items() if not isinstance(v, bool | int | float | str)]:
        raise ProtoError(f"AgentBlob: scalar {str(bad[0])[:100]!r} is not a number or string")
    try:
        if _checksum(tensors) != checksum:
            raise ProtoError("AgentBlob: checksum mismatch")
        arrays = {name: _array(name, t) for name, t in tensors.items()}
    except ProtoError:
        raise
    except Exception as exc:
        raise ProtoError(f"AgentBlob: bad tensor: {exc}") from None
    if both := set(arrays) & set(scalars):
        raise ProtoError(f"AgentBlob: {sorted(map(str, both))[0]!r} is both a tensor and a scalar")
    state: dict = {"arch": arch}
    _nest({**arrays, **scalars}, state)
    return agent, version, state
