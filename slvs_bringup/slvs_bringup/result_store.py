"""Resume-safe store of per-point path-optimizer results.

One JSON file per finished point (`point_0003.json`), each written atomically (temp file,
fsync, rename), plus `run.json` naming the path it belongs to. A run killed at any
instant leaves every finished point intact and no partial file, so a rerun resumes at the
first unfinished point and loses none. A store made for another path is refused.
"""

import json
import os
import re

from slvs_phase.atomic import write_text

_POINT_FILE = re.compile(r'^point_(\d{4,})\.json$')


class PointResultStore:
    """Results of one path run in `directory`.

    Parameters
    ----------
    directory : str or path
        Created when missing.
    path_fingerprint : str
        `TorchPath.fingerprint()` of the path; a store holding another path raises.
    n_points : int
        Points of the path.
    restart : bool
        Discard the results found (start over) instead of resuming.
    """

    def __init__(self, directory, path_fingerprint, n_points, restart=False):
        self.directory = os.fspath(directory)
        self.n_points = int(n_points)
        os.makedirs(self.directory, exist_ok=True)
        run_file = os.path.join(self.directory, 'run.json')
        if os.path.exists(run_file) and not restart:
            try:
                with open(run_file) as f:
                    run = json.load(f)
            except (OSError, ValueError) as exc:
                raise ValueError(f'{run_file} is unreadable ({exc}); pass restart to start '
                                 f'the run over') from exc
            if run.get('path_fingerprint') != path_fingerprint:
                raise ValueError(f'{self.directory} holds results of another path '
                                 f'({run.get("path_fingerprint")} != {path_fingerprint}); '
                                 f'use another output folder or restart')
        else:
            for k in self.done_indices():
                os.unlink(self._file(k))
        write_text(run_file, json.dumps(
            {'path_fingerprint': path_fingerprint, 'n_points': self.n_points}, indent=1))

    def _file(self, index):
        return os.path.join(self.directory, f'point_{index:04d}.json')

    def save(self, index, result):
        """Store the result (a JSON-able dict) of point `index`, atomically."""
        if not 0 <= index < self.n_points:
            raise ValueError(f'point index {index} outside 0 .. {self.n_points - 1}')
        record = dict(result, index=int(index))
        write_text(self._file(index), json.dumps(record, indent=1, sort_keys=True))

    def load(self, index):
        """The stored result of point `index`, or None."""
        try:
            with open(self._file(index)) as f:
                return json.load(f)
        except FileNotFoundError:
            return None

    def done_indices(self):
        """Sorted indices with a stored result."""
        out = []
        for name in os.listdir(self.directory):
            m = _POINT_FILE.match(name)
            if m:
                out.append(int(m.group(1)))
        return sorted(k for k in out if k < self.n_points)

    def first_unfinished(self):
        """The lowest index without a result, or None when all are done."""
        done = set(self.done_indices())
        for k in range(self.n_points):
            if k not in done:
                return k
        return None

    def results(self):
        """All stored results, in index order."""
        return [r for r in (self.load(k) for k in self.done_indices()) if r is not None]

    def complete(self):
        return self.first_unfinished() is None
