"""shm_clean: only unmapped, old Fast DDS files of this user go, with their lock files."""

import os
import time

from slvs_bringup import shm_clean


def _touch(path, age):
    with open(path, 'wb') as f:
        f.write(b'\0' * 16)
    t = time.time() - age
    os.utime(path, (t, t))


def test_stale_files_skip_mapped_young_and_foreign(tmp_path):
    d = str(tmp_path)
    for name, age in (('fastrtps_old', 120), ('fastrtps_old_el', 120), ('fastrtps_mapped', 120),
                      ('fastrtps_young', 5), ('fastrtps_port7000', 300), ('other_file', 300)):
        _touch(os.path.join(d, name), age)
    mapped = {os.path.join(d, 'fastrtps_mapped')}
    stale = shm_clean.stale_files(d, min_age=60.0, mapped=mapped)
    assert sorted(os.path.basename(p) for p in stale) == [
        'fastrtps_old', 'fastrtps_old_el', 'fastrtps_port7000']


def test_clean_removes_them(tmp_path, monkeypatch):
    d = str(tmp_path)
    _touch(os.path.join(d, 'fastrtps_gone'), 120)
    _touch(os.path.join(d, 'fastrtps_kept'), 1)
    monkeypatch.setattr(shm_clean, 'mapped_paths', lambda proc='/proc': set())
    n, _ = shm_clean.clean(d, min_age=60.0)
    assert n == 1 and sorted(os.listdir(d)) == ['fastrtps_kept']
    assert shm_clean.clean(d, min_age=60.0, dry_run=True)[0] == 0


def test_this_process_mapping_is_seen(tmp_path):
    # a live rclpy participant maps its segment: it is never stale
    import rclpy
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node('shm_clean_probe', context=ctx)
        mine = {p for p in shm_clean.mapped_paths() if '/fastrtps_' in p}
        assert mine, 'the participant maps no Fast DDS segment'
        assert not set(shm_clean.stale_files(min_age=0.0)) & mine
        node.destroy_node()
    finally:
        ctx.try_shutdown()
