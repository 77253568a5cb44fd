"""TwinLoop's processes: thin Zenoh adapters over the core library (twinloop) and the wire contract (proto)."""
