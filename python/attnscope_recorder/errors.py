"""The recorder's error type, shared by capture, recording and the adapters."""


class RecorderError(RuntimeError):
    """The recorder cannot do what it was asked; the message says why."""
