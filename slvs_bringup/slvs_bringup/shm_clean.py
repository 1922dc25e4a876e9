"""Remove Fast DDS shared-memory files that no process uses any more.

Every participant of the SLVS profile (slvs_bringup/config/fastdds_localhost.xml) owns a
32 MiB segment in /dev/shm, fully touched (RAM); a process that is killed (SIGKILL, a
crashed test) leaves its segment behind. `clean()` removes the `fastrtps_*` files of this
user that no process maps and that are older than `min_age` s (a participant maps its
segment right after creating it). Run by the test session (conftest.py) and `./slvs demo`;
also `python -m slvs_bringup.shm_clean [--dry-run]`.
"""

import argparse
import os
import time

SHM_DIR = '/dev/shm'
PREFIX = 'fastrtps_'


def mapped_paths(proc='/proc'):
    """Paths under SHM_DIR that some readable process maps (set of str)."""
    out = set()
    for pid in os.listdir(proc):
        if not pid.isdigit():
            continue
        try:
            with open(os.path.join(proc, pid, 'maps')) as f:
                for line in f:
                    i = line.find(SHM_DIR + '/')
                    if i >= 0:
                        out.add(line[i:].strip().removesuffix(' (deleted)'))
        except OSError:       # gone meanwhile, or another user's process
            continue
    return out


def stale_files(shm_dir=SHM_DIR, min_age=60.0, now=None, mapped=None):
    """The Fast DDS files of this user in `shm_dir` that nobody maps, older than `min_age` s.

    A lock file `<segment>_el` counts as stale with its segment.
    """
    now = time.time() if now is None else now
    mapped = mapped_paths() if mapped is None else mapped
    uid = os.getuid()
    names = [n for n in os.listdir(shm_dir) if n.startswith(PREFIX)]
    stale = []
    for n in names:
        if n.endswith('_el'):
            continue
        path = os.path.join(shm_dir, n)
        try:
            st = os.stat(path)
        except OSError:
            continue
        if st.st_uid != uid or now - st.st_mtime < min_age or path in mapped:
            continue
        stale.append(path)
        if n + '_el' in names:
            stale.append(path + '_el')
    return stale


def clean(shm_dir=SHM_DIR, min_age=60.0, dry_run=False):
    """Remove `stale_files`; returns (files removed, bytes freed)."""
    removed, freed = 0, 0
    for path in stale_files(shm_dir, min_age):
        try:
            size = os.stat(path).st_blocks * 512
            if not dry_run:
                os.unlink(path)
        except OSError:
            continue
        removed += 1
        freed += size
    return removed, freed


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--dry-run', action='store_true', help='list, remove nothing')
    ap.add_argument('--min-age', type=float, default=60.0, help='s (default 60)')
    ns = ap.parse_args(argv)
    if ns.dry_run:
        for p in stale_files(min_age=ns.min_age):
            print(p)
    n, freed = clean(min_age=ns.min_age, dry_run=ns.dry_run)
    print(f'{"would remove" if ns.dry_run else "removed"} {n} stale Fast DDS files '
          f'({freed / 2**20:.0f} MiB)')


if __name__ == '__main__':
    main()
