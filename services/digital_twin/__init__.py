"""The digital twin as its own process: snapshot Phi over Zenoh, what-if training (the core engine), sync."""
