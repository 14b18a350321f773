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


class ControllerError(SunramError, RuntimeError):
    """The pneumatic controller link failed or answered out of protocol."""


class FeedbackError(SunramError, ValueError):
    """A needle measurement, filter state or feedback setting that cannot be used."""


class SegmenterError(SunramError, RuntimeError):
    """The external needle-segmentation service timed out, closed, or answered out of format."""


class GuardError(SunramError, ValueError):
    """A set-point the joint guard refuses (outside a limit, too fast, not finite); never sent."""


class ScannerError(SunramError, RuntimeError):
    """The scanner link (Access-i REST or image stream) failed, timed out or answered no."""


class ImageMessageError(ScannerError):
    """An image-stream message that cannot be read (not JSON or cut short, pixel data that is
    not base64 or does not fill rows × columns); ``number`` is its frame number, if readable."""

    def __init__(self, message: str, number: int | None = None):
        super().__init__(message)
        self.number = number


class IgtlError(SunramError, RuntimeError):
    """An OpenIGTLink peer sent an oversized, corrupt or unexpected message, or went silent."""


class SessionError(SunramError, RuntimeError):
    """A session phase cannot start (an input missing) or stopped safely (a device failed)."""
