"""Two hosts on one machine: two network namespaces joined by a veth pair, for `flexsat sil --two-hosts`.

Each namespace holds its loopback and one end of the veth pair, with the only addresses it has; there is
no route out, so no traffic leaves the two. A process runs in a namespace under ``ip netns exec``.
DDS between them is real UDP, and discovery across the veth is unicast to the static peer: automatic
discovery stays on the namespace's own loopback (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST; OFF would
disable the static peers too) and ROS_STATIC_PEERS names the other namespace's address. (Under LOCALHOST
rmw_fastrtps sets its own transports, UDPv4 and shared memory, whatever FASTDDS_BUILTIN_TRANSPORTS says;
shared memory carries only what stays on one host, as Fast DDS tells hosts apart by their addresses.)
Creating namespaces needs root (CAP_NET_ADMIN); :class:`NamespaceError` says so when it is refused.
"""
from __future__ import annotations

import os
import subprocess
import time
from typing import Mapping, Sequence

SUBNET = '10.203.{}.{}'      # /30 per pair of namespaces, the third octet from the process id
HOSTS = ('plant', 'controller')
LINK_TIMEOUT = 30.0          # s for the veth pair to carry traffic once both ends are up


class NamespaceError(RuntimeError):
    """A namespace or veth could not be created (not root, or no netns support)."""


def _ip(*args: str) -> None:
    proc = subprocess.run(['ip', *args], capture_output=True, text=True)
    if proc.returncode != 0:
        raise NamespaceError(f'ip {" ".join(args)}: {proc.stderr.strip() or "failed"}')


class TwoHosts:
    """Context manager: namespaces ``<tag>-plant`` and ``<tag>-controller`` joined by a veth pair,
    removed on exit whatever happened. ``address[host]``, ``command(host, cmd)``, ``env(host, base)``."""

    def __init__(self, tag: str | None = None):
        pid = os.getpid()
        self.tag = tag or f'fx{pid}'
        self.names = {h: f'{self.tag}-{h}' for h in HOSTS}
        self.veth = {h: f'{self.tag[:10]}{h[0]}' for h in HOSTS}
        octet = pid % 250 + 1
        self.address = {'plant': SUBNET.format(octet, 1), 'controller': SUBNET.format(octet, 2)}
        self._made: list[str] = []

    def __enter__(self) -> 'TwoHosts':
        try:
            for h in HOSTS:
                _ip('netns', 'add', self.names[h])
                self._made.append(self.names[h])
            a, b = HOSTS
            _ip('link', 'add', self.veth[a], 'netns', self.names[a], 'type', 'veth',
                'peer', 'name', self.veth[b], 'netns', self.names[b])
            for h in HOSTS:
                ns = self.names[h]
                _ip('-n', ns, 'addr', 'add', f'{self.address[h]}/30', 'dev', self.veth[h])
                _ip('-n', ns, 'link', 'set', self.veth[h], 'up')
                _ip('-n', ns, 'link', 'set', 'lo', 'up')
            self._wait_running()
        except BaseException:
            self.remove()
            raise
        return self

    def _wait_running(self, timeout: float = LINK_TIMEOUT) -> None:
        # An end set up is operational (RUNNING) only when the kernel's link watch gets to it, up to 1 s
        # later (measured: the second end 0.26-0.37 s). Fast DDS reads the addresses of RUNNING interfaces
        # once, at participant creation: a node created before then finds none but loopback, takes the
        # no-address host id, advertises only 127.0.0.1 and is never found from the other host
        # (measured: the plant waited for the controller in 3 of 4 realtime runs).
        deadline = time.monotonic() + timeout
        for h in HOSTS:
            while ' state UP ' not in subprocess.run(['ip', '-n', self.names[h], '-o', 'link', 'show', 'dev',
                                                      self.veth[h]], capture_output=True, text=True).stdout:
                if time.monotonic() > deadline:
                    raise NamespaceError(f'{self.veth[h]} in {self.names[h]} not running after {timeout:g} s')
                time.sleep(0.05)

    def __exit__(self, *exc) -> None:
        self.remove()

    def remove(self) -> None:
        """Delete the namespaces (the veth pair goes with them)."""
        while self._made:
            subprocess.run(['ip', 'netns', 'del', self._made.pop()], capture_output=True)

    def host_of(self, node: str) -> str:
        """The plant and what records it on one host, the controller side on the other."""
        return 'plant' if node in ('plant', 'recorder') else 'controller'

    def peer(self, host: str) -> str:
        return self.address[HOSTS[1 - HOSTS.index(host)]]

    def command(self, host: str, cmd: Sequence[str]) -> list[str]:
        return ['ip', 'netns', 'exec', self.names[host], *cmd]

    def env(self, host: str, base: Mapping[str, str]) -> dict[str, str]:
        env = dict(base)
        env.update(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_STATIC_PEERS=self.peer(host))
        return env

    def veth_packets(self, host: str) -> int:
        """Packets sent on this host's veth end: proof that the run crossed it."""
        out = subprocess.run(['ip', '-n', self.names[host], '-s', 'link', 'show', self.veth[host]],
                             capture_output=True, text=True, check=True).stdout.split('\n')
        tx = next(i for i, line in enumerate(out) if line.strip().startswith('TX:'))
        return int(out[tx + 1].split()[1])
