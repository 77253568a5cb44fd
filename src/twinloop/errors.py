"""The one error type for input the core refuses: raised before anything changes."""


class InputError(ValueError):
    """A request refused as malformed (a bad tick, an unknown vehicle, an agent state that does not fit);
    the object that refused it is unchanged. Services answer it as a rejection and count it per key."""
