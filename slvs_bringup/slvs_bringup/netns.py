"""Linux network namespaces as stand-in PCs for tests: the cell PC and the compute PC apart.

`TwoHosts` makes two namespaces joined by one veth pair on a private /24 of the test's own
(nothing leaves the machine: the namespaces have no route elsewhere), and removes them
again on exit, also when the test failed. Each host gets a hostname of its own (a UTS
namespace per command), so Fast DDS does not take the two for one machine and use shared
memory between them: every byte crosses the veth link, as it would cross a cable.

Needs root and iproute2 (`ip`); `unavailable()` says why not where they are missing, so a
test can skip with that reason.
"""

import os
import shutil
import subprocess
import uuid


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
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc):
        for ns in reversed(self._made):
            _ip('netns', 'del', ns, check=False)
        self._made = []
