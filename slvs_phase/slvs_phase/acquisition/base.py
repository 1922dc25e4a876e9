"""The small interface every camera and projector backend of the trigger driver implements.

A capture sequence is, for each pattern of a `PatternSet`: `Projector.show(pattern)`, wait
the exposure settling delay, `FrameSource.trigger()`, `FrameSource.grab(timeout)`. The
sequencer (slvs_phase.acquisition.sequencer) drives these calls, one thread at a time, and
handles timeouts, retries and aborts; backends only talk to their device.

Images are 2-D numpy arrays (rows, columns) of uint8 (mono8) or uint16 (mono16). Stamps are
integer nanoseconds of the camera's clock when the device reports one, else of the host's
clock at the moment the frame arrived (`Frame.clock` says which).

Errors: a backend raises `FrameTimeout` when no frame arrives in time and `BadFrame` when a
frame arrives but is unusable; both are worth a retry. `DeviceError` means the device
itself failed (cannot open, window cannot be created, USB gone): the sequencer aborts at
once. All three derive from `AcquisitionError`.
"""

import abc
from dataclasses import dataclass

import numpy as np


class AcquisitionError(RuntimeError):
    """Base of the errors raised by backends and the sequencer."""


class FrameTimeout(AcquisitionError):
    """No frame arrived within the per-frame timeout (retryable)."""


class BadFrame(AcquisitionError):
    """A frame arrived but cannot be used: wrong size, dtype or pattern (retryable)."""


class DeviceError(AcquisitionError):
    """The device failed or is not usable; retrying the frame will not help."""


#: Frame.clock values
CLOCK_CAMERA = 'camera'
CLOCK_HOST = 'host'
CLOCK_RECORDED = 'recorded'


@dataclass(frozen=True)
class Frame:
    """One camera exposure.

    Attributes
    ----------
    image : numpy.ndarray
        Shape (rows, columns), dtype uint8 or uint16.
    stamp_ns : int
        Exposure time, nanoseconds, in the clock named by `clock`.
    clock : str
        'camera' (the device's timestamp), 'host' (arrival time on this computer, the
        camera gave none) or 'recorded' (from a recording's manifest).
    """

    image: np.ndarray
    stamp_ns: int
    clock: str = CLOCK_HOST


def check_image(image, what='camera frame'):
    """Return `image` as a 2-D uint8/uint16 array, or raise BadFrame naming what is wrong."""
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim != 2 or a.size == 0:
        raise BadFrame(f'{what} must be a 2-D mono image, got shape {a.shape}')
    if a.dtype not in (np.uint8, np.uint16):
        raise BadFrame(f'{what} must be mono8 or mono16 (uint8/uint16), got dtype {a.dtype}')
    return a


class Projector(abc.ABC):
    """Something that displays fringe patterns: a window, a LightCrafter, a simulator."""

    def open(self, pattern_set):  # noqa: A003 (the backend interface)
        """Acquire the device and prepare to show the patterns of `pattern_set`.

        Raises DeviceError when the device cannot be used.
        """

    def begin(self, sequence_id, count):
        """A sequence of `count` frames with id `sequence_id` starts. Default: nothing."""

    def use(self, pattern_set):
        """Show the patterns of `pattern_set` from now on (called before every sequence).

        The set given to `open`, a changed one (pattern.* parameters changed at run time)
        or a calibration view (`slvs_phase.patterns.CalibrationSequence`: flat frames,
        column and row sets). Default: nothing (a projector that draws from the pattern
        itself). Raises DeviceError when the device cannot show it.
        """

    @abc.abstractmethod
    def show(self, pattern):
        """Display one pattern of the set given to `use` (or `open`)."""

    def close(self):
        """Release the device; safe to call twice or without `open`."""


class FrameSource(abc.ABC):
    """Something that delivers camera frames: a GenICam camera, a recording, a simulator."""

    #: a backend that dictates the pattern set (a recording) sets this to a PatternSet
    pattern_set = None

    def open(self):  # noqa: A003 (the backend interface)
        """Acquire the device. Raises DeviceError when it cannot be used."""

    def begin(self, sequence_id, count):
        """A sequence of `count` frames with id `sequence_id` starts. Default: nothing."""

    def set_exposure(self, exposure_s):
        """Expose the following frames for `exposure_s` seconds (exposure control, HDR).

        Default: DeviceError, the source cannot set its exposure (a recording).
        """
        raise DeviceError(f'{type(self).__name__} cannot set its exposure')

    def trigger(self):
        """Start the exposure of the next frame (software trigger).

        Where the device streams continuously, drop the frames exposed before this call.
        Default: nothing.
        """

    @abc.abstractmethod
    def grab(self, timeout):
        """Wait at most `timeout` seconds for the frame of the last trigger.

        Returns
        -------
        Frame

        Raises
        ------
        FrameTimeout, BadFrame, DeviceError
        """

    def close(self):
        """Release the device; safe to call twice or without `open`."""
