"""The simulator's one user-facing error."""


class SimConfigError(ValueError):
    """A scene, shape or config the simulator cannot run; the message is one line."""
