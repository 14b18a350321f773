"""Domain errors. Each message says what was expected, what arrived, and what to do."""


class SunramError(Exception):
    """Base class of every error sunram_lab raises on purpose."""


class UnreachableError(SunramError, ValueError):
    """A tip/direction pair the Sunram 7 cannot reach: a helper circle is missed or a joint
    limit is exceeded. ``reason`` names the circle or the joint."""

    def __init__(self, message: str, reason: str = ""):
        super().__init__(message)
        self.reason = reason


class DicomError(SunramError, ValueError):
    """A DICOM file or series that cannot give a trustworthy volume (names the file and tag)."""


class CalibrationError(SunramError, RuntimeError):
    """Marker detection or registration that cannot give a trustworthy ``rbf_from_pcs``."""


class PlanningError(SunramError, ValueError):
    """A target, entry or path that cannot be planned (outside the breast, unreachable, ...)."""


class DeviceError(SunramError, RuntimeError):
    """A device failed, timed out, or sent something that cannot be read: the base of every
    error the hardware clients raise about their peers (``LinkError``, ``ScannerError``,
    ``IgtlError``, ``SegmenterError``). The session treats any of them as a device fault."""


class LinkError(DeviceError):
    """The pneumatic controller's serial link failed, answered out of protocol, or cannot be
    used (the port cannot be opened, the position is not known). ``ControllerError`` is the
    same class.

    Attributes
    ----------
    reason : what happened, when the link was lost ("unplugged", "no_ack", "nack_storm",
        "nack", "done_timeout"; "unsynchronised" for a move before ``resync``), or "".
    last_acknowledged_steps : (5,) int64 library steps the board last reported, or None.
    """

    def __init__(self, message: str, reason: str = "", last_acknowledged_steps=None):
        super().__init__(message)
        self.reason = reason
        self.last_acknowledged_steps = last_acknowledged_steps


#: The controller's errors are the link's (one class, two names: ``except ControllerError``
#: and ``except LinkError`` catch the same).
ControllerError = LinkError


class FeedbackError(SunramError, ValueError):
    """A needle measurement, filter state or feedback setting that cannot be used."""


class SegmenterError(DeviceError):
    """The external needle-segmentation service timed out, closed, or answered out of format."""


class GuardError(SunramError, ValueError):
    """A set-point the joint guard refuses (outside a limit, too fast, not finite, not whole
    steps); never sent. Our own refusal, not a device's fault: not a ``DeviceError``."""


class ScannerError(DeviceError):
    """The scanner link (Access-i REST or image stream) failed, timed out or answered no."""


class ImageMessageError(ScannerError):
    """An image-stream message that cannot be read (not JSON or cut short, pixel data that is
    not base64 or does not fill rows × columns); ``number`` is its frame number, if readable."""

    def __init__(self, message: str, number: int | None = None):
        super().__init__(message)
        self.number = number


class IgtlError(DeviceError):
    """An OpenIGTLink peer sent an oversized, corrupt or unexpected message, or went silent."""


class SessionError(SunramError, RuntimeError):
    """A session phase cannot start (an input missing) or stopped safely (a device failed)."""
