"""Linux network namespaces as stand-in PCs for tests: the cell PC and the compute PC apart.

`TwoHosts` makes two namespaces joined by one veth pair on a private /24 of the test's own
(nothing leaves the machine: the namespaces have no route elsewhere), and removes them
again on exit, also when the test failed. Each host has an address of its own (Fast DDS
derives its host id from the machine's IPv4 addresses, so it does not take the two for one
machine and use shared memory between them: every byte crosses the veth link, as it would
cross a cable) and a hostname of its own (a UTS namespace per command, for logs).

A participant binds the whitelisted addresses it finds on interfaces that are up *and
running* when it starts, and never looks again. A veth end is running only once the
kernel's link watch has seen the carrier of both ends, some time after `ip link set up`
(up to ~1 s here); a node started before that binds 127.0.0.1 only and is never found
from the other host. So `TwoHosts` hands the hosts out only when both ends are running
(`wait_running`, a bounded wait on the kernel's link events). (A link taken down and up
again under running nodes is no such problem: their sockets stay bound to the address.)

Needs root and iproute2 (`ip`); `unavailable()` says why not where they are missing, so a
test can skip with that reason.
"""

import fcntl
import os
import select
import shutil
import socket
import struct
import subprocess
import sys
import time
import uuid

_IFF_UP, _IFF_RUNNING, _SIOCGIFFLAGS, _RTMGRP_LINK = 0x1, 0x40, 0x8913, 0x1


def unavailable():
    """None when namespaces can be made here, else the reason (for pytest.skip)."""
    if os.geteuid() != 0:
        return 'network namespaces need root (ip netns add)'
    for tool in ('ip', 'unshare'):
        if shutil.which(tool) is None:
            return f'{tool} (iproute2 / util-linux) is not installed'
    probe = f'slvs_probe_{uuid.uuid4().hex[:6]}'
    r = subprocess.run(['ip', 'netns', 'add', probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f'ip netns add failed: {r.stderr.strip()}'
    subprocess.run(['ip', 'netns', 'del', probe], capture_output=True)
    return None


def interface_flags(name):
    """The flags (IFF_*, int) of interface `name` in this process's network namespace.

    The same flags getifaddrs(3) gives Fast DDS when it looks for its interfaces.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        ifreq = struct.pack('16sH22x', name.encode(), 0)
        return struct.unpack('16sH22x', fcntl.ioctl(s, _SIOCGIFFLAGS, ifreq))[1]


def wait_interface_running(name, timeout):
    """Wait until interface `name` (this namespace) is up and running; False after `timeout` s.

    Woken by the kernel's link events (rtnetlink), not by polling.
    """
    want = _IFF_UP | _IFF_RUNNING
    with socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, socket.NETLINK_ROUTE) as events:
        events.bind((0, _RTMGRP_LINK))      # subscribed before the first look: none missed
        deadline = time.monotonic() + timeout
        while interface_flags(name) & want != want:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([events], [], [], left)[0]:
                return False
            events.recv(65536)
    return True


def _ip(*args, check=True):
    r = subprocess.run(['ip', *args], capture_output=True, text=True)
    if check and r.returncode != 0:
        raise RuntimeError(f'ip {" ".join(args)}: {r.stderr.strip()}')
    return r


class Host:
    """One namespace: its name, address and interface; commands run inside it."""

    def __init__(self, ns, hostname, address, interface):
        self.ns, self.hostname, self.address, self.interface = ns, hostname, address, interface

    def command(self, argv):
        """The command `argv` wrapped to run in this namespace under its own hostname."""
        inner = f'hostname {self.hostname} && exec "$@"'
        return ['ip', 'netns', 'exec', self.ns, 'unshare', '--uts', 'sh', '-c', inner,
                'sh', *argv]

    def run(self, argv, **kwargs):
        return subprocess.run(self.command(argv), **kwargs)

    def popen(self, argv, **kwargs):
        return subprocess.Popen(self.command(argv), **kwargs)

    def link(self, up):
        """Take this host's link to the other down (False) or up (True)."""
        _ip('-n', self.ns, 'link', 'set', self.interface, 'up' if up else 'down')

    def wait_running(self, timeout=10.0):
        """Wait until this host's link interface is up and running (at most `timeout` s).

        Raises RuntimeError naming the interface and its flags when it is not.
        """
        r = subprocess.run(['ip', 'netns', 'exec', self.ns, sys.executable, '-m',
                            'slvs_bringup.netns', 'wait-running', self.interface, str(timeout)],
                           capture_output=True, text=True, timeout=timeout + 30)
        if r.returncode != 0:
            raise RuntimeError(f'{self.ns}: {(r.stdout + r.stderr).strip()}')

    def counters(self):
        """(rx_bytes, tx_bytes) of this host's link interface."""
        base = ['cat']
        out = []
        for d in ('rx_bytes', 'tx_bytes'):
            r = subprocess.run(['ip', 'netns', 'exec', self.ns, *base,
                                f'/sys/class/net/{self.interface}/statistics/{d}'],
                               capture_output=True, text=True, check=True)
            out.append(int(r.stdout))
        return tuple(out)


class TwoHosts:
    """Two namespaces `<tag>_cell` and `<tag>_compute` on 10.<a>.<b>.1 / .2 over one veth.

    Use as a context manager; the namespaces (and with them the veth pair) are deleted on
    exit whatever happened inside.
    """

    def __init__(self, subnet='10.231.17', tag=None, mtu=1500):
        tag = tag or f'slvs{uuid.uuid4().hex[:6]}'
        self.tag, self.subnet, self.mtu = tag, subnet, mtu
        self.cell = Host(f'{tag}_cell', 'slvs-cell-pc', f'{subnet}.1', 'eth_cell')
        self.compute = Host(f'{tag}_compute', 'slvs-compute-pc', f'{subnet}.2', 'eth_comp')
        self._made = []

    def __enter__(self):
        try:
            for h in (self.cell, self.compute):
                _ip('netns', 'add', h.ns)
                self._made.append(h.ns)
                _ip('-n', h.ns, 'link', 'set', 'lo', 'up')
            _ip('link', 'add', self.cell.interface, 'netns', self.cell.ns, 'mtu', str(self.mtu),
                'type', 'veth', 'peer', 'name', self.compute.interface, 'netns',
                self.compute.ns, 'mtu', str(self.mtu))
            for h in (self.cell, self.compute):
                # an IPv4-only cell network (no IPv6 link-local address in duplicate
                # address detection while the first participants start)
                subprocess.run(['ip', 'netns', 'exec', h.ns, 'sysctl', '-qw',
                                f'net.ipv6.conf.{h.interface}.disable_ipv6=1'],
                               capture_output=True)
                _ip('-n', h.ns, 'addr', 'add', f'{h.address}/24', 'dev', h.interface)
                _ip('-n', h.ns, 'link', 'set', h.interface, 'up')
            self.wait_running()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def wait_running(self, timeout=10.0):
        """Wait until both ends of the link are up and running (each at most `timeout` s)."""
        for h in (self.cell, self.compute):
            h.wait_running(timeout)

    def __exit__(self, *exc):
        for ns in reversed(self._made):
            _ip('netns', 'del', ns, check=False)
        self._made = []


def _main(argv):
    if len(argv) != 3 or argv[0] != 'wait-running':
        print('usage: python -m slvs_bringup.netns wait-running INTERFACE TIMEOUT_S',
              file=sys.stderr)
        return 2
    name, timeout = argv[1], float(argv[2])
    if wait_interface_running(name, timeout):
        return 0
    print(f'{name} not running after {timeout} s (flags {interface_flags(name):#x})')
    return 1


if __name__ == '__main__':
    sys.exit(_main(sys.argv[1:]))
