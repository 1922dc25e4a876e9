"""Saved calibration captures: a folder a user can recalibrate from offline.

Layout::

    <folder>/
      manifest.yaml        kind (rig | hand_eye), board, sequence (CalibrationSequence
                           .to_dict), image size and dtype, frame format, views (names)
      robot_poses.yaml     hand_eye: b_T_e of every view ({translation, rotation} blocks,
                           m and [qx, qy, qz, qw]), by view name
      view_000/            one folder per view: 000_white.png, 001_black.png,
                           002_columns_00.png ... (PNG: 8- or 16-bit grey, lossless) or
                           frames.npy (the (count, H, W) stack)

A rig capture holds the whole sequence per view; a hand-eye capture the white frame only
(000_white.png). The manifest is written last and atomically: a folder without one is an
unfinished capture. A `staged` writer (the live capture through the graph) goes one step
further: it writes into `<folder>.partial` and renames it to `<folder>` in `close()`, so
`<folder>` appears complete or not at all; `abort()` (Ctrl-C, an error) removes the
staging folder.
"""

import os
import shutil

import cv2
import numpy as np
from slvs_phase.atomic import write_text as atomic_write_text
from slvs_phase.calibrate.board import Board
from slvs_phase.calibration import pose_from_dict, pose_to_dict
from slvs_phase.patterns import CalibrationSequence, FlatPattern
import yaml

KINDS = ('rig', 'hand_eye')
FORMATS = ('png', 'npy')


def _frame_names(sequence, kind):
    if kind == 'hand_eye':
        return ['000_white']
    names = []
    for k, p in enumerate(sequence.items()):
        if isinstance(p, FlatPattern):
            names.append(f'{k:03d}_{p.name}')
        else:
            names.append(f'{k:03d}_{p.direction}_{p.index:02d}')
    return names


class CaptureWriter:
    """Writes a capture folder view by view; `close()` writes the manifest."""

    def __init__(self, folder, kind, board, sequence, fmt='png', staged=False):
        if kind not in KINDS:
            raise ValueError(f'capture kind must be one of {", ".join(KINDS)}, got {kind!r}')
        if fmt not in FORMATS:
            raise ValueError(f'frame format must be png or npy, got {fmt!r}')
        self.folder, self.kind, self.board, self.sequence, self.fmt = (
            os.fspath(folder), kind, board, sequence, fmt)
        self.final = self.folder
        if os.path.exists(os.path.join(self.folder, 'manifest.yaml')):
            raise ValueError(f'{self.folder} already holds a capture (manifest.yaml)')
        if staged:
            if os.path.isdir(self.final) and os.listdir(self.final):
                raise ValueError(f'{self.final} exists and is not empty; a staged capture '
                                 f'writes a new folder')
            self.folder = self.final.rstrip(os.sep) + '.partial'
            if os.path.exists(self.folder):
                shutil.rmtree(self.folder)     # an interrupted earlier capture
        self.staged = bool(staged)
        os.makedirs(self.folder, exist_ok=True)
        self.views, self.poses = [], {}
        self.shape = self.dtype = None

    def add_view(self, frames, b_T_e=None):
        """Save one view's frames ((count, H, W); hand_eye: (H, W) white or a stack)."""
        frames = np.asarray(frames)
        if self.kind == 'hand_eye':
            frames = frames[:1] if frames.ndim == 3 else frames[None]
            if b_T_e is None:
                raise ValueError('a hand-eye view needs the robot pose b_T_e')
        elif frames.ndim != 3 or frames.shape[0] != self.sequence.count:
            raise ValueError(f'a rig view has {self.sequence.count} frames, got {frames.shape}')
        if frames.dtype not in (np.uint8, np.uint16):
            raise TypeError(f'frames must be uint8 or uint16, got {frames.dtype}')
        if self.shape is None:
            self.shape, self.dtype = frames.shape[1:], frames.dtype
        elif frames.shape[1:] != self.shape or frames.dtype != self.dtype:
            raise ValueError('every view of a capture must have the same size and dtype')
        name = f'view_{len(self.views):03d}'
        d = os.path.join(self.folder, name)
        os.makedirs(d, exist_ok=True)
        if self.fmt == 'npy':
            np.save(os.path.join(d, 'frames.npy'), frames)
        else:
            for fn, f in zip(_frame_names(self.sequence, self.kind), frames):
                if not cv2.imwrite(os.path.join(d, fn + '.png'), f):
                    raise OSError(f'cannot write {d}/{fn}.png')
        if b_T_e is not None:
            self.poses[name] = pose_to_dict(np.asarray(b_T_e, np.float64))
        self.views.append(name)
        return name

    def close(self):
        """Write robot_poses.yaml and the manifest (atomically); returns the folder."""
        if self.poses:
            atomic_write_text(os.path.join(self.folder, 'robot_poses.yaml'),
                              yaml.safe_dump(self.poses, sort_keys=True))
        man = {'kind': self.kind, 'board': self.board.to_dict(),
               'sequence': self.sequence.to_dict(), 'format': self.fmt,
               'image_width': int(self.shape[1]) if self.shape else 0,
               'image_height': int(self.shape[0]) if self.shape else 0,
               'dtype': str(np.dtype(self.dtype)) if self.dtype else 'uint8',
               'views': list(self.views)}
        atomic_write_text(os.path.join(self.folder, 'manifest.yaml'),
                          yaml.safe_dump(man, sort_keys=False))
        if self.staged:
            if os.path.isdir(self.final):
                os.rmdir(self.final)           # empty (checked at the start)
            os.rename(self.folder, self.final)
            self.folder, self.staged = self.final, False
        return self.folder

    def abort(self):
        """Drop an unfinished staged capture (its staging folder); no-op otherwise."""
        if self.staged and os.path.isdir(self.folder):
            shutil.rmtree(self.folder, ignore_errors=True)


class Capture:
    """A saved capture (see the module docstring); `frames(name)` loads one view."""

    def __init__(self, folder):
        self.folder = os.fspath(folder)
        path = os.path.join(self.folder, 'manifest.yaml')
        try:
            with open(path) as f:
                man = yaml.safe_load(f)
        except OSError as exc:
            raise ValueError(f'{self.folder} is not a capture folder (no readable '
                             f'manifest.yaml: {exc})') from exc
        try:
            self.kind = man['kind']
            self.board = Board.from_dict(man['board'])
            self.sequence = CalibrationSequence.from_dict(man['sequence'])
            self.fmt = man.get('format', 'png')
            self.views = [str(v) for v in man['views']]
            self.dtype = np.dtype(man.get('dtype', 'uint8'))
        except (KeyError, TypeError) as exc:
            raise ValueError(f'{path}: needs kind, board, sequence and views ({exc!r})') from exc
        if self.kind not in KINDS:
            raise ValueError(f'{path}: kind must be rig or hand_eye, got {self.kind!r}')
        self.poses = {}
        pp = os.path.join(self.folder, 'robot_poses.yaml')
        if os.path.exists(pp):
            with open(pp) as f:
                d = yaml.safe_load(f) or {}
            self.poses = {k: pose_from_dict(v, f'robot pose {k}') for k, v in d.items()}
        if self.kind == 'hand_eye':
            missing = [v for v in self.views if v not in self.poses]
            if missing:
                raise ValueError(f'{pp}: no robot pose for {", ".join(missing)}')

    def frames(self, name):
        """The frames of view `name`, (count, H, W) (hand_eye: count 1)."""
        d = os.path.join(self.folder, name)
        if self.fmt == 'npy':
            return np.load(os.path.join(d, 'frames.npy'))
        out = []
        for fn in _frame_names(self.sequence, self.kind):
            p = os.path.join(d, fn + '.png')
            img = cv2.imread(p, cv2.IMREAD_UNCHANGED)
            if img is None:
                raise ValueError(f'cannot read frame {p}')
            out.append(img)
        return np.stack(out).astype(self.dtype, copy=False)
