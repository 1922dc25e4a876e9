"""Projector backends: pygame window (SDL dummy driver), LightCrafter 4500 over a fake USB."""

import sys

import numpy as np
import pytest

from slvs_phase.acquisition.base import DeviceError
from slvs_phase.acquisition.lightcrafter import LightCrafter4500, LightCrafterProjector
from slvs_phase.acquisition.projector_window import WindowProjector
from slvs_phase.patterns import dual_frequency

pygame = pytest.importorskip('pygame')
PSET = dual_frequency(steps=4, fringes=8, width=96, height=40)


@pytest.fixture
def window():
    w = WindowProjector(display=0, fullscreen=False, video_driver='dummy')
    yield w
    w.close()


def test_window_shows_each_pattern_pixel_exact(window):
    window.open(PSET)
    for p in PSET.patterns():
        window.show(p)
        np.testing.assert_array_equal(window.shown_image(), PSET.image(p, np.uint8))


def test_window_shows_calibration_views_and_a_changed_set(window):
    from slvs_phase.patterns import calibration_sequence
    window.open(PSET)
    cal = calibration_sequence(steps=3, fringes=4, width=PSET.width, height=PSET.height)
    window.use(cal)
    seen = set()
    for f in cal.patterns():           # white, black, column and row fringes
        window.show(f)
        np.testing.assert_array_equal(window.shown_image(), cal.image(f, np.uint8))
        seen.add(f.direction)
    assert seen == {'flat', 'columns', 'rows'}
    other = dual_frequency(steps=3, fringes=4, width=PSET.width, height=PSET.height)
    window.use(other)                  # pattern.* changed at run time: no stale frames
    for p in other.patterns():
        window.show(p)
        np.testing.assert_array_equal(window.shown_image(), other.image(p, np.uint8))
    with pytest.raises(DeviceError, match='the sequence is 48 x 40 px but the projector '
                                          'window is 96 x 40 px'):
        window.use(dual_frequency(steps=3, fringes=4, width=48, height=40))


@pytest.mark.parametrize('kwargs, match', [
    ({'display': 3, 'fullscreen': False}, 'display 3 does not exist: SDL sees 1 display'),
    ({'display': 0, 'fullscreen': True}, r'is 1024 x 768 px but the patterns are 96 x 40 px'),
])
def test_window_that_cannot_open_says_why(kwargs, match):
    w = WindowProjector(video_driver='dummy', **kwargs)
    with pytest.raises(DeviceError, match=match):
        w.open(PSET)
    w.close()
    with pytest.raises(DeviceError, match='not open'):
        w.show(PSET.patterns()[0])


def test_fullscreen_on_a_display_of_the_pattern_size():
    pset = dual_frequency(steps=3, fringes=4, width=1024, height=768)
    w = WindowProjector(display=0, fullscreen=True, video_driver='dummy')
    try:
        w.open(pset)
        w.show(pset.patterns()[4])
        np.testing.assert_array_equal(w.shown_image()[0], pset.image(pset.patterns()[4])[0])
    finally:
        w.close()


def test_missing_pygame_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, 'pygame', None)
    with pytest.raises(DeviceError, match='needs pygame'):
        WindowProjector(video_driver='dummy').open(PSET)


# -- LightCrafter: only the USB layer is fake -------------------------------------------

class FakeUsb:
    """Records the 64-byte HID reports pycrafter4500 writes; answers every read."""

    def __init__(self, fail_after=None):
        self.reports = []
        self.configured = False
        self.resets = 0
        self.fail_after = fail_after

    def set_configuration(self):
        self.configured = True

    def write(self, endpoint, data):
        if self.fail_after is not None and len(self.reports) >= self.fail_after:
            raise OSError('[Errno 19] No such device')
        assert endpoint == 1 and len(data) == 64
        self.reports.append(bytes(data))
        return 64

    def read(self, endpoint, size):
        return bytes(size)

    def reset(self):
        self.resets += 1

    def commands(self):
        """(cmd2, cmd3, payload) of every report."""
        out = []
        for r in self.reports:
            length = r[2] | r[3] << 8
            out.append((r[5], r[4], r[6:6 + length - 2]))
        return out


@pytest.fixture
def fast_usb(monkeypatch):
    import pycrafter4500.pycrafter4500 as pc
    monkeypatch.setattr(pc.time, 'sleep', lambda s: None)  # its 20 ms per command


def make(fake):
    return LightCrafter4500(find=lambda idVendor, idProduct: fake
                            if (idVendor, idProduct) == (0x0451, 0x6401) else None)


def test_pattern_mode_sends_the_dlpc350_sequence(fast_usb):
    fake = FakeUsb()
    lcr = make(fake)
    lcr.open()
    lcr.pattern_mode(exposure_s=1 / 60, bit_depth=8, led='white')
    cmds = fake.commands()
    assert [(c2, c3) for c2, c3, _ in cmds] == [
        (0x1a, 0x24), (0x1a, 0x1b), (0x1a, 0x22), (0x1a, 0x31), (0x1a, 0x23), (0x1a, 0x29),
        (0x1a, 0x33), (0x1a, 0x32), (0x1a, 0x34), (0x1a, 0x33), (0x1a, 0x1a), (0x1a, 0x24),
        (0x1a, 0x24)]
    assert cmds[0][2] == bytes([0]) and cmds[-1][2] == bytes([2])  # stop ... start
    assert cmds[1][2] == bytes([1])  # pattern display mode
    assert cmds[2][2] == bytes([0])  # input source: video port
    assert cmds[3][2] == bytes([0, 1, 0, 0])  # 1 LUT entry, repeat, 1 pattern per TRIG_OUT2
    period = int(round(1e6 / 60))
    assert cmds[5][2] == period.to_bytes(4, 'little') * 2  # exposure = frame period, us
    assert cmds[8][2] == bytes([0b01, 0x78, 0x00])  # trig type 1, pattern 0; 8 bit, RGB LEDs
    lcr.close()
    assert fake.resets == 1


def test_video_mode_power_and_projector_wrapper(fast_usb):
    fake = FakeUsb()
    proj = LightCrafterProjector(WindowProjector(fullscreen=False, video_driver='dummy'),
                                 mode='video', lightcrafter=make(fake), standby_on_close=True)
    proj.open(PSET)
    p = PSET.patterns()[5]
    proj.show(p)
    np.testing.assert_array_equal(proj.window.shown_image(), PSET.image(p))
    proj.close()
    cmds = [(c2, c3, payload) for c2, c3, payload in fake.commands()]
    assert cmds[0] == (0x02, 0x00, bytes([0]))  # leave standby
    assert cmds[1][:2] == (0x1a, 0x24) and cmds[2] == (0x1a, 0x1b, bytes([0]))  # video mode
    assert cmds[-1] == (0x02, 0x00, bytes([1]))  # standby on close


def test_lightcrafter_faults_are_device_errors(fast_usb):
    with pytest.raises(DeviceError, match='no LightCrafter 4500 on USB'):
        LightCrafter4500(find=lambda **kw: None).open()
    with pytest.raises(DeviceError, match='not open'):
        LightCrafter4500().video_mode()
    fake = FakeUsb(fail_after=3)
    lcr = make(fake)
    lcr.open()
    with pytest.raises(DeviceError, match='pattern mode failed: OSError.*No such device'):
        lcr.pattern_mode(0.01)
    with pytest.raises(ValueError, match='exposure'):
        lcr.pattern_mode(10.0)
    with pytest.raises(ValueError, match='bit depth'):
        lcr.pattern_mode(0.01, bit_depth=3)
    with pytest.raises(ValueError, match='LED'):
        lcr.pattern_mode(0.01, led='uv')
    with pytest.raises(ValueError, match='mode'):
        LightCrafterProjector(None, mode='fast')
