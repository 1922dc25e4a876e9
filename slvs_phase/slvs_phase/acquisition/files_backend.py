"""Files backend: replay recorded fringe sequences through the graph.

A recording is a folder with a manifest `manifest.yaml` and one lossless image file per
frame (16-bit PNG, 8-bit PNG, or .npy). The manifest:

    format: slvs-fringe-recording
    version: 1
    pattern_set:                  # the set the frames were captured with
      width: 912                  # projector px
      height: 1140
      amplitude_offset: 0.5
      amplitude: 0.5
      groups: [{period_px: 912.0, steps: 10}, {period_px: 57.0, steps: 10}]
    sequences:                    # one or more recorded sequences, replayed in turn
      - frames:                   # every pattern of the set, in any order
          - {file: seq0000/frame_000.png, group: 0, step: 0, stamp_ns: 1700000000000000000}
          ...

The recording dictates the pattern set (`FilesSource.pattern_set`), so the driver publishes
the metadata the frames were really captured with. `show(pattern)` selects the frame
recorded for that (group, step); `grab` returns it exactly as stored (bit-exact). Every
`begin` moves on to the next recorded sequence; after the last one the replay starts again
(`loop=True`) or reports the recording exhausted.

`write_recording` writes such a folder (atomically: files first, manifest last, each via a
temporary file and rename), e.g. from captured frames.
"""

import os
import time

import cv2
import numpy as np
from slvs_phase import atomic
from slvs_phase.acquisition.base import (
    check_image, CLOCK_HOST, CLOCK_RECORDED, DeviceError, Frame, FrameSource, Projector)
from slvs_phase.patterns import PatternGroup, PatternSet
import yaml

MANIFEST = 'manifest.yaml'
FORMAT = 'slvs-fringe-recording'
VERSION = 1


def pattern_set_to_dict(pattern_set):
    """The manifest's `pattern_set` block for a PatternSet."""
    return {'width': int(pattern_set.width), 'height': int(pattern_set.height),
            'amplitude_offset': float(pattern_set.amplitude_offset),
            'amplitude': float(pattern_set.amplitude),
            'groups': [{'period_px': float(g.period_px), 'steps': int(g.steps)}
                       for g in pattern_set.groups]}


def pattern_set_from_dict(d, what='pattern_set'):
    """Inverse of `pattern_set_to_dict`; ValueError naming the bad field."""
    if not isinstance(d, dict) or not isinstance(d.get('groups'), list):
        raise ValueError(f'{what}: expected a mapping with a list of groups, got {d!r}')
    try:
        groups = [PatternGroup(float(g['period_px']), int(g['steps'])) for g in d['groups']]
        return PatternSet(groups, int(d.get('width', 912)), int(d.get('height', 1140)),
                          float(d.get('amplitude_offset', 0.5)), float(d.get('amplitude', 0.5)))
    except (KeyError, TypeError) as exc:
        raise ValueError(f'{what}: every group needs period_px and steps ({exc})') from exc


def _read_image(path):
    if path.endswith('.npy'):
        return np.load(path, allow_pickle=False)
    image = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DeviceError(f'cannot read recorded frame {path} (missing or not an image)')
    return image


def write_recording(folder, pattern_set, sequences, image_format='png'):
    """Write a recording folder the files backend replays.

    Parameters
    ----------
    folder : str
        Created if missing; an existing manifest is replaced.
    pattern_set : PatternSet
    sequences : list of list of (Pattern, Frame)
        Each inner list holds every pattern of the set once.
    image_format : {'png', 'npy'}
        Both are lossless for mono8 and mono16.

    Returns
    -------
    str
        Path of the manifest.
    """
    if image_format not in ('png', 'npy'):
        raise ValueError(f"image_format must be 'png' or 'npy', got {image_format!r}")
    os.makedirs(folder, exist_ok=True)
    entries = []
    for si, seq in enumerate(sequences):
        sub = f'seq{si:04d}'
        os.makedirs(os.path.join(folder, sub), exist_ok=True)
        frames = []
        for pattern, frame in seq:
            image = check_image(frame.image, 'recorded frame')
            rel = f'{sub}/frame_{pattern.index:03d}.{image_format}'
            path = os.path.join(folder, rel)
            if image_format == 'npy':
                atomic.write(path, lambda f, a=image: np.save(f, a, allow_pickle=False))
            else:
                ok, buf = cv2.imencode('.png', image)
                if not ok:
                    raise ValueError(f'PNG encoding failed for {rel}')
                atomic.write_bytes(path, buf.tobytes())
            frames.append({'file': rel, 'group': int(pattern.group), 'step': int(pattern.step),
                           'stamp_ns': int(frame.stamp_ns)})
        entries.append({'frames': frames})
    manifest = {'format': FORMAT, 'version': VERSION,
                'pattern_set': pattern_set_to_dict(pattern_set), 'sequences': entries}
    path = os.path.join(folder, MANIFEST)
    text = yaml.safe_dump(manifest, sort_keys=False).encode()
    atomic.write_bytes(path, text)
    return path


def read_manifest(folder):
    """Parse and check a recording's manifest.

    Returns
    -------
    pattern_set : PatternSet
    sequences : list of dict
        Each maps (group, step) -> (absolute file path, stamp_ns or None).

    Raises
    ------
    ValueError
        Missing or malformed manifest, frames missing or duplicated, or files missing.
    """
    path = os.path.join(folder, MANIFEST)
    if not os.path.isfile(path):
        raise ValueError(f'recording folder {folder!r} has no {MANIFEST}')
    with open(path) as f:
        try:
            m = yaml.safe_load(f)
        except yaml.YAMLError as exc:
            raise ValueError(f'{path} is not valid YAML: {exc}') from exc
    if not isinstance(m, dict) or m.get('format') != FORMAT:
        raise ValueError(f'{path}: not an SLVS fringe recording (format: {FORMAT} expected)')
    if m.get('version') != VERSION:
        raise ValueError(f'{path}: manifest version {m.get("version")!r} is not supported '
                         f'(expected {VERSION})')
    pattern_set = pattern_set_from_dict(m.get('pattern_set'), f'{path}: pattern_set')
    wanted = {(p.group, p.step) for p in pattern_set.patterns()}
    seqs = m.get('sequences')
    if not isinstance(seqs, list) or not seqs:
        raise ValueError(f'{path}: needs a non-empty list of sequences')
    out = []
    for si, seq in enumerate(seqs):
        frames = seq.get('frames') if isinstance(seq, dict) else None
        if not isinstance(frames, list):
            raise ValueError(f'{path}: sequence {si} has no list of frames')
        table = {}
        for fi, fr in enumerate(frames):
            try:
                key = (int(fr['group']), int(fr['step']))
                file = os.path.join(folder, str(fr['file']))
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(f'{path}: sequence {si} frame {fi} needs file, group and '
                                 f'step ({exc})') from exc
            if key not in wanted:
                raise ValueError(f'{path}: sequence {si} frame {fi} has group/step {key}, '
                                 f'which the pattern set does not have')
            if key in table:
                raise ValueError(f'{path}: sequence {si} records group/step {key} twice')
            if not os.path.isfile(file):
                raise ValueError(f'{path}: sequence {si} frame {fi}: file {file} is missing')
            stamp = fr.get('stamp_ns')
            table[key] = (file, None if stamp is None else int(stamp))
        missing = sorted(wanted - set(table))
        if missing:
            raise ValueError(f'{path}: sequence {si} lacks the frames of group/step '
                             f'{missing[:5]}{" ..." if len(missing) > 5 else ""}')
        out.append(table)
    return pattern_set, out


class FilesSource(Projector, FrameSource):
    """Projector and frame source that replay a recording folder.

    Parameters
    ----------
    folder : str
        The recording (see the module docstring).
    loop : bool
        Replay from the first sequence again after the last.
    stamps : {'recorded', 'now'}
        Frame stamps from the manifest, or the host clock at the grab (for graphs that
        check freshness).
    """

    def __init__(self, folder, loop=True, stamps='recorded', now_ns=None):
        if stamps not in ('recorded', 'now'):
            raise ValueError(f"stamps must be 'recorded' or 'now', got {stamps!r}")
        self.folder = folder
        self.loop = bool(loop)
        self.stamps = stamps
        self._now_ns = now_ns or time.time_ns
        self.pattern_set = None
        self._sequences = None
        self._next = 0
        self._current = None
        self._pattern = None

    def open(self, pattern_set=None):  # noqa: A003 (the backend interface)
        try:
            self.pattern_set, self._sequences = read_manifest(self.folder)
        except (ValueError, OSError) as exc:
            raise DeviceError(str(exc)) from exc
        self._next = 0

    def begin(self, sequence_id, count):
        if self._sequences is None:
            raise DeviceError('the recording is not open')
        if self._next >= len(self._sequences):
            if not self.loop:
                raise DeviceError(f'recording {self.folder} is exhausted: all '
                                  f'{len(self._sequences)} sequences were replayed')
            self._next = 0
        self._current = self._sequences[self._next]
        self._next += 1

    def show(self, pattern):
        self._pattern = pattern

    def grab(self, timeout):
        if self._current is None or self._pattern is None:
            raise DeviceError('grab before begin/show on the recording')
        key = (self._pattern.group, self._pattern.step)
        if key not in self._current:
            raise DeviceError(f'the recording has no frame for group/step {key}')
        path, stamp = self._current[key]
        try:
            image = check_image(_read_image(path), f'recorded frame {path}')
        except (OSError, ValueError) as exc:
            raise DeviceError(f'cannot read recorded frame {path}: {exc}') from exc
        if self.stamps == 'now' or stamp is None:
            return Frame(image, int(self._now_ns()), CLOCK_HOST)
        return Frame(image, stamp, CLOCK_RECORDED)

    def close(self):
        self._current = None
