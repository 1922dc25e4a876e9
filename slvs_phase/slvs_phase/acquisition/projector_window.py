"""Projector backend: a full-screen window on the projector's display (pygame / SDL2).

The LightCrafter 4500 in video mode is an HDMI display of 912 x 1140 px; this backend
opens a borderless full-screen window on display `display` (SDL's display index) and shows
each pattern there, pixel for pixel: a display whose size differs from the pattern set's is
refused (scaling would change the fringe period). `fullscreen=False` opens an ordinary
window of the pattern size (bench set-ups, debugging).

pygame is optional (`pip install pygame`: its wheels bundle SDL2). Headless tests use SDL's
dummy video driver (`video_driver='dummy'`, i.e. SDL_VIDEODRIVER=dummy), which has one
1024 x 768 display and still keeps the window's pixels readable (`shown_image`).

SDL wants one thread to create, draw and close a window; the capture worker does all three.
"""

import os

import numpy as np

from slvs_phase.acquisition.base import DeviceError, Projector


def _import_pygame():
    os.environ.setdefault('PYGAME_HIDE_SUPPORT_PROMPT', '1')
    try:
        import pygame
    except ImportError as exc:
        raise DeviceError('the projector window needs pygame (pip install pygame, or the '
                          'Debian package python3-pygame)') from exc
    return pygame


class WindowProjector(Projector):
    """Show patterns in a window on a chosen display.

    Parameters
    ----------
    display : int
        SDL display index (0 = primary).
    fullscreen : bool
        Full-screen window, which must match the pattern size exactly.
    video_driver : str
        SDL video driver to force ('' = SDL's choice; 'dummy' for headless tests).
    """

    def __init__(self, display=0, fullscreen=True, video_driver=''):
        if not (isinstance(display, (int, np.integer)) and display >= 0):
            raise ValueError(f'display must be an index >= 0, got {display!r}')
        self.display = int(display)
        self.fullscreen = bool(fullscreen)
        self.video_driver = video_driver
        self._pg = None
        self._surface = None
        self._frames = None
        self.pattern_set = None
        self.shown = None

    def open(self, pattern_set):  # noqa: A003 (the backend interface)
        pg = _import_pygame()
        if self.video_driver:
            os.environ['SDL_VIDEODRIVER'] = self.video_driver
        try:
            pg.display.init()
        except pg.error as exc:
            raise DeviceError(f'cannot open the projector window: no usable display '
                              f'({exc}); is DISPLAY set, or use video_driver dummy') from exc
        self._pg = pg
        try:
            n = pg.display.get_num_displays()
            if self.display >= n:
                raise DeviceError(f'projector display {self.display} does not exist: SDL '
                                  f'sees {n} display(s) (0 .. {n - 1})')
            size = (int(pattern_set.width), int(pattern_set.height))
            desktop = tuple(pg.display.get_desktop_sizes()[self.display])
            if self.fullscreen and desktop != size:
                raise DeviceError(f'projector display {self.display} is {desktop[0]} x '
                                  f'{desktop[1]} px but the patterns are {size[0]} x '
                                  f"{size[1]} px; set the display to the projector's "
                                  f'native mode or use a windowed projector')
            flags = (pg.FULLSCREEN | pg.NOFRAME) if self.fullscreen else 0
            self._surface = pg.display.set_mode(size, flags, display=self.display)
            pg.display.set_caption('slvs projector')
            pg.mouse.set_visible(False)
        except pg.error as exc:
            self.close()
            raise DeviceError(f'cannot open the projector window on display '
                              f'{self.display}: {exc}') from exc
        except DeviceError:
            self.close()
            raise
        self.pattern_set = pattern_set
        self._frames = {}

    def use(self, pattern_set):
        """Draw the frames of `pattern_set` from now on (same size as the opened set)."""
        if pattern_set is self.pattern_set:
            return
        if self._surface is None:
            raise DeviceError('the projector window is not open')
        size = (int(pattern_set.width), int(pattern_set.height))
        if size != (int(self.pattern_set.width), int(self.pattern_set.height)):
            raise DeviceError(f'the sequence is {size[0]} x {size[1]} px but the projector '
                              f'window is {self.pattern_set.width} x '
                              f'{self.pattern_set.height} px')
        self.pattern_set = pattern_set
        self._frames = {}

    def _rgb(self, pattern):
        # a (width, height, 3) array in pygame's column-major surface layout; the whole
        # image, not one row: row fringes and flat frames vary along the columns too
        frame = self._frames.get(pattern.index)
        if frame is None:
            image = self.pattern_set.image(pattern, np.uint8)
            frame = np.ascontiguousarray(np.broadcast_to(
                image.T[:, :, None], (self.pattern_set.width, self.pattern_set.height, 3)))
            self._frames[pattern.index] = frame
        return frame

    def show(self, pattern):
        if self._surface is None:
            raise DeviceError('the projector window is not open')
        pg = self._pg
        for event in pg.event.get():
            if event.type == pg.QUIT:
                self.close()
                raise DeviceError('the projector window was closed')
        try:
            pg.surfarray.blit_array(self._surface, self._rgb(pattern))
            pg.display.flip()
        except pg.error as exc:
            raise DeviceError(f'drawing into the projector window failed: {exc}') from exc
        self.shown = pattern

    def shown_image(self):
        """The window's current pixels as a (height, width) uint8 array (green channel)."""
        if self._surface is None:
            raise DeviceError('the projector window is not open')
        return self._pg.surfarray.array3d(self._surface)[:, :, 1].T.copy()

    def close(self):
        if self._pg is not None:
            try:
                self._pg.display.quit()
            except Exception:
                pass
        self._surface = None
        self._frames = None
