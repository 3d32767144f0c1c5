"""User-facing errors.

Everything a user can cause (bad files, bad arguments, bad parameters) raises a subclass of
:class:`XAvatarError`.  The CLI prints its message on one line and exits non-zero, without a
traceback; library users catch it like any ``ValueError``.
"""


class XAvatarError(ValueError):
    """An error caused by the user's input, with a message that says what to fix."""


class BodyModelError(XAvatarError):
    """Missing or invalid body-model files, or invalid body-model parameters."""


class DataError(XAvatarError):
    """A dataset folder or file that does not match the expected layout."""


class MissingDependencyError(XAvatarError):
    """An optional dependency (an extra such as ``xavatar[register]``) is not installed."""


class RegistrationError(XAvatarError):
    """Invalid input to scan registration (images, detections, scans, cameras)."""
