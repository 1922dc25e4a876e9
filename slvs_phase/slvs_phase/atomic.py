"""Atomic file writes: a reader sees the old file or the new one, never a part of either.

The one home for writing results, calibrations, paths and images. Each write goes to a
temporary file in the target's own directory (so the final rename never crosses a file
system), which is flushed and fsynced, then renamed over the target with os.replace, and
the directory is fsynced so that the rename itself survives a power cut. If the writer
raises, the temporary file is removed and the old target is left as it was.

The new file gets the permissions a plain open() would give it (0o666 masked by the
process umask), not the 0o600 of a bare tempfile.mkstemp.
"""

import os
import tempfile


def _umask():
    """The process umask, read without changing it where /proc allows (Linux)."""
    try:
        with open('/proc/self/status') as f:
            for line in f:
                if line.startswith('Umask:'):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # elsewhere: set and restore (briefly visible to other threads)
    os.umask(mask)
    return mask


def _fsync_directory(directory):
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return  # a platform without directory handles: the rename is still atomic
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems refuse fsync on a directory
    finally:
        os.close(fd)


def write(path, writer, binary=True, encoding='utf-8'):
    """Atomically replace `path` with what `writer(f)` writes to the open file object f.

    Parameters
    ----------
    path : str or os.PathLike
        The target file; its directory is created when missing.
    writer : callable
        Called once with the open temporary file (binary, or text in `encoding` when
        `binary` is False); whatever it writes becomes the new content. An exception from
        it propagates, and the target is then unchanged.
    binary : bool
        Open the temporary file in binary (default) or text mode.
    encoding : str
        Text encoding when `binary` is False.
    """
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix='.' + os.path.basename(path) + '.', suffix='.tmp',
                               dir=directory)
    try:
        mode = 'wb' if binary else 'w'
        with os.fdopen(fd, mode, **({} if binary else {'encoding': encoding})) as f:
            os.fchmod(f.fileno(), 0o666 & ~_umask())
            writer(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_directory(directory)


def write_bytes(path, data):
    """Atomically replace `path` with the bytes `data` (bytes-like)."""
    write(path, lambda f: f.write(data))


def write_text(path, text, encoding='utf-8'):
    """Atomically replace `path` with the string `text` (written in `encoding`)."""
    write(path, lambda f: f.write(text), binary=False, encoding=encoding)
