"""The one error type for anything that arrives malformed."""


class WireError(ValueError):
    """A message, payload or encoded image that cannot be accepted.

    ``cause`` is a short stable tag (e.g. ``"shape"``, ``"nan"``) so receivers can count
    and log each kind of rejection once; the message text says exactly what was wrong.
    """

    def __init__(self, message: str, *, cause: str = "invalid") -> None:
        super().__init__(message)
        self.cause = cause
