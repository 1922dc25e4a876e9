"""TI DLP LightCrafter 4500 over USB (pycrafter4500's DLPC350 command layer).

Two ways to use the projector:

- video mode: the LightCrafter is an HDMI display; `LightCrafterProjector(mode='video')`
  switches it to video mode and shows the patterns in a `WindowProjector`. Pair it with
  a free-running or software-triggered camera and a settling delay.
- pattern mode with hardware triggering: `mode='pattern'` sets the DLPC350 to display
  the video input as one 8-bit pattern per video frame (green channel, VSYNC-triggered,
  `exposure_s` long), so TRIG_OUT_1 pulses for every pattern exposure. Wire TRIG_OUT_1 to
  the camera's trigger line and use the GenICam backend with trigger_mode 'hardware'. The
  patterns are still drawn into the window (the pattern source is the video port).

pycrafter4500.pattern_mode() hard-codes three LUT entries and asserts on its inputs, so
the sequence is issued here with its `dlpc350` commands: stop, display mode pattern, input
source video, one LUT entry repeated, VSYNC trigger, exposure = frame period, LUT entry
(trigger type 1 as pycrafter4500 uses for VSYNC, 8-bit pattern 0 = green bits 7..0), close
mailbox, validate, start.

Only the USB layer is replaced in tests: `find` is usb.core.find by default, and the fake
device answers `set_configuration`, `write`, `read` and `reset`.
"""

import math

from slvs_phase.acquisition.base import DeviceError, Projector

VENDOR_ID = 0x0451
PRODUCT_ID = 0x6401
LED_MASKS = {'red': 0b001, 'green': 0b010, 'blue': 0b100, 'white': 0b111}
BIT_DEPTHS = (1, 2, 4, 7, 8)


class LightCrafter4500:
    """Commands of the DLPC350 controller of a LightCrafter 4500.

    Parameters
    ----------
    find : callable, optional
        find(idVendor=, idProduct=) -> USB device or None (default usb.core.find).
    """

    def __init__(self, find=None):
        self._find = find
        self._dev = None
        self._lcr = None

    def open(self):  # noqa: A003 (the backend interface)
        try:
            import pycrafter4500
            if self._find is None:
                import usb.core
                self._find = usb.core.find
        except ImportError as exc:
            raise DeviceError('the LightCrafter backend needs pycrafter4500 and pyusb '
                              '(pip install pycrafter4500 pyusb)') from exc
        try:
            dev = self._find(idVendor=VENDOR_ID, idProduct=PRODUCT_ID)
        except Exception as exc:
            raise DeviceError(f'USB lookup of the LightCrafter failed: {exc} (is libusb '
                              f'installed?)') from exc
        if dev is None:
            raise DeviceError('no LightCrafter 4500 on USB (VID 0451, PID 6401): is it '
                              'plugged in and powered, and may this user open it (udev rule)?')
        try:
            dev.set_configuration()
        except Exception as exc:
            raise DeviceError(f'cannot configure the LightCrafter USB device: {exc}') from exc
        self._dev = dev
        self._lcr = pycrafter4500.dlpc350(dev)

    def _run(self, what, *calls):
        if self._lcr is None:
            raise DeviceError('the LightCrafter is not open')
        try:
            for name, *args in calls:
                getattr(self._lcr, name)(*args)
        except Exception as exc:
            raise DeviceError(f'LightCrafter {what} failed: {type(exc).__name__}: '
                              f'{exc}') from exc

    def power_up(self):
        """Leave standby."""
        self._run('power-up', ('set_power_mode', False))

    def standby(self):
        """Stop any pattern sequence and enter standby."""
        self._run('standby', ('pattern_display', 'stop'), ('set_power_mode', True))

    def video_mode(self):
        """Display the HDMI input as video."""
        self._run('video mode', ('pattern_display', 'stop'), ('set_display_mode', 'video'))

    def pattern_mode(self, exposure_s, bit_depth=8, led='white'):
        """Display each video frame as one pattern, VSYNC-triggered, with TRIG_OUT_1.

        Parameters
        ----------
        exposure_s : float
            Pattern exposure = frame period, s (at most the video frame period, e.g.
            1/60 s at 60 Hz input).
        bit_depth : int
            1, 2, 4, 7 or 8 bits.
        led : {'red', 'green', 'blue', 'white'}
        """
        if not (math.isfinite(exposure_s) and 100e-6 <= exposure_s <= 1.0):
            raise ValueError(f'LightCrafter exposure must be between 100 us and 1 s, '
                             f'got {exposure_s!r} s')
        if bit_depth not in BIT_DEPTHS:
            raise ValueError(f'LightCrafter bit depth must be one of {BIT_DEPTHS}, '
                             f'got {bit_depth!r}')
        if led not in LED_MASKS:
            raise ValueError(f'LightCrafter LED must be one of {", ".join(LED_MASKS)}, '
                             f'got {led!r}')
        period_us = int(round(exposure_s * 1e6))
        pat_num = {1: 7, 2: 3, 4: 1, 7: 0, 8: 0}[bit_depth]
        self._run('pattern mode',
                  ('pattern_display', 'stop'),
                  ('set_display_mode', 'pattern'),
                  ('set_pattern_input_source', 'video'),
                  ('set_pattern_config', 1, True, 1, 0),
                  ('set_pattern_trigger_mode', 'vsync'),
                  ('set_exposure_frame_period', period_us, period_us),
                  ('open_mailbox', 2),
                  ('mailbox_set_address', 0),
                  ('send_pattern_lut', 1, pat_num, bit_depth, LED_MASKS[led]),
                  ('open_mailbox', 0),
                  ('start_pattern_lut_validate',),
                  ('pattern_display', 'start'),
                  ('pattern_display', 'start'))  # the second start: as pycrafter4500 does

    def close(self):
        dev, self._dev, self._lcr = self._dev, None, None
        if dev is not None:
            try:
                dev.reset()
            except Exception:
                pass


class LightCrafterProjector(Projector):
    """The LightCrafter 4500: USB control plus the window its video port shows.

    Parameters
    ----------
    window : WindowProjector
        Draws the patterns on the LightCrafter's display.
    mode : {'video', 'pattern'}
    exposure_s : float
        Pattern-mode exposure, s.
    lightcrafter : LightCrafter4500, optional
        (Tests pass one with a fake USB layer.)
    standby_on_close : bool
        Put the projector in standby when closed.
    """

    def __init__(self, window, mode='video', exposure_s=1 / 60, lightcrafter=None,
                 standby_on_close=False):
        if mode not in ('video', 'pattern'):
            raise ValueError(f"LightCrafter mode must be 'video' or 'pattern', got {mode!r}")
        self.window = window
        self.mode = mode
        self.exposure_s = float(exposure_s)
        self.lcr = lightcrafter or LightCrafter4500()
        self.standby_on_close = bool(standby_on_close)

    def open(self, pattern_set):  # noqa: A003 (the backend interface)
        self.lcr.open()
        try:
            self.lcr.power_up()
            if self.mode == 'video':
                self.lcr.video_mode()
            else:
                self.lcr.pattern_mode(self.exposure_s)
            self.window.open(pattern_set)
        except Exception:
            self.lcr.close()
            raise

    def use(self, pattern_set):
        self.window.use(pattern_set)

    def show(self, pattern):
        self.window.show(pattern)

    def close(self):
        self.window.close()
        try:
            if self.standby_on_close and self.lcr._lcr is not None:
                self.lcr.standby()
        except DeviceError:
            pass
        self.lcr.close()
