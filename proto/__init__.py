"""TwinLoop's wire contract: every Zenoh key expression and every payload, in one place.

* `proto.keys`: the key space, rooted at `twinloop/<deployment>/` so two stacks can share a router;
* `proto.messages`: a typed schema (pydantic) per message;
* `proto.codec`: the versioned msgpack envelope, strict decoding with per-key reject counters, and the
  weight blob (agent id, version, architecture signature, per-tensor dtype/shape/bytes, checksum).

See proto/README.md for the table of keys.
"""

from proto.codec import (
           PROTO_VERSION,
           ProtoError,
           RejectCounter,
           decode,
           decode_agent_blob,
           encode,
           encode_agent_blob,
)
from proto.keys import Keys

__all__ = ["PROTO_VERSION", "Keys", "ProtoError", "RejectCounter", "decode", "decode_agent_blob", "encode",
           "encode_agent_blob"]
