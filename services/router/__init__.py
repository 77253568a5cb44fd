"""The project's own Zenoh router."""
