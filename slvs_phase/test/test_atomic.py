"""slvs_phase.atomic: the target is the old file or the new one, never a part, never a temp."""

import os
import stat

import pytest
from slvs_phase import atomic


class _Boom(RuntimeError):
    pass


def test_write_text_and_bytes_replace_the_file(tmp_path):
    path = tmp_path / 'sub' / 'result.json'
    atomic.write_text(path, 'first\n')
    assert path.read_text() == 'first\n'
    atomic.write_text(path, 'second é\n')
    assert path.read_text(encoding='utf-8') == 'second é\n'
    atomic.write_bytes(path, b'\x00\x01')
    assert path.read_bytes() == b'\x00\x01'
    assert os.listdir(path.parent) == ['result.json']


def test_a_failing_writer_leaves_the_old_file_intact(tmp_path):
    path = tmp_path / 'rig.yaml'
    path.write_text('old content\n')

    def half_then_fail(f):
        f.write(b'new content, half of it')
        raise _Boom('disk full, say')

    with pytest.raises(_Boom):
        atomic.write(path, half_then_fail)
    assert path.read_text() == 'old content\n'
    assert os.listdir(tmp_path) == ['rig.yaml']   # the temporary file is gone
    # and when there was no file before, there is none after
    with pytest.raises(_Boom):
        atomic.write(tmp_path / 'new.bin', half_then_fail)
    assert os.listdir(tmp_path) == ['rig.yaml']


def test_the_new_file_has_the_permissions_of_a_plain_open(tmp_path):
    old = os.umask(0o027)
    try:
        atomic.write_text(tmp_path / 'a.txt', 'x')
        with open(tmp_path / 'b.txt', 'w') as f:
            f.write('x')
    finally:
        os.umask(old)
    mode = stat.S_IMODE(os.stat(tmp_path / 'a.txt').st_mode)
    assert mode == stat.S_IMODE(os.stat(tmp_path / 'b.txt').st_mode) == 0o640


def test_text_writer_callback(tmp_path):
    path = tmp_path / 'table.csv'
    atomic.write(path, lambda f: f.writelines(['a,b\n', '1,2\n']), binary=False)
    assert path.read_text() == 'a,b\n1,2\n'
