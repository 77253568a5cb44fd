"""Agent states on disk: a msgpack file of plain arrays (safe to load, language-neutral, no pickle).

Arrays are encoded as {"__nd__": True, "dtype", "shape", "data": raw bytes}; everything else is msgpack's own.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

FORMAT = "twinloop-checkpoint/1"


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.hasobject:
            raise TypeError("object arrays cannot be stored (only numeric arrays)")
        return {"__nd__": True, "dtype": obj.dtype.str, "shape": list(obj.shape), "data": obj.tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _decode(obj: dict) -> Any:
    if obj.get("__nd__") is True:
        arr = np.frombuffer(obj["data"], dtype=np.dtype(obj["dtype"]))
        return arr.reshape(obj["shape"]).copy()
    return obj


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpack(blob: bytes) -> Any:
    return msgpack.unpackb(blob, object_hook=_decode, raw=False, strict_map_key=False)


def save_agents(path: Path, agents: dict[str, dict], meta: dict | None = None) -> None:
    """Write {vid: agent state} atomically (tmp file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_bytes(pack({"format": FORMAT, "meta": meta or {}, "agents": agents}))
    os.replace(tmp, path)


def load_agents(path: Path) -> tuple[dict[str, dict], dict]:
    data = unpack(Path(path).read_bytes())
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ValueError(f"{path} is not a {FORMAT} file")
    return data["agents"], data["meta"]
