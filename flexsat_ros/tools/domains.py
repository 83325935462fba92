"""DDS isolation for everything that starts node processes: a ROS domain of its own, this host only.

:func:`claim_domain_id` leases a ``ROS_DOMAIN_ID`` that no other cooperating run on this machine holds
(an ``fcntl.flock`` on a lock file under the system temp dir; the kernel drops the lock when the holder
dies, so a crashed run never leaks an id). :func:`ros_env` builds the environment for a child: that
domain, discovery limited to this host, unbuffered output. Pure standard library, Linux/POSIX.
"""
from __future__ import annotations

import contextlib
import fcntl
import os
import random
import sys
import tempfile
from typing import Iterable, Mapping

__all__ = ['DOMAIN_IDS', 'DomainLease', 'claim_domain_id', 'domain_lock_dir', 'ros_env', 'environ']

#: Domain ids handed out.  Fast DDS/Cyclone map a domain to UDP ports 7400 + 250 * id + ...;
#: ids above ~101 collide with Linux's ephemeral port range, and 0 is everybody's default.
DOMAIN_IDS = range(1, 101)

# Variables that would reach outside the claimed domain / this host, or that are deprecated.
_ROS_ENV_REMOVE = ('ROS_LOCALHOST_ONLY', 'ROS_STATIC_PEERS', 'ROS_DISCOVERY_SERVER',
                   'ROS_SUPER_CLIENT')



def domain_lock_dir() -> str:
    """Directory of the per-domain lock files (shared by every user of this machine)."""
    return os.path.join(tempfile.gettempdir(), 'flexsat_ros-domain-locks')


class DomainLease:
    """A ``ROS_DOMAIN_ID`` held for this process until :meth:`release` or process death.

    Keep a reference for as long as the id is in use; a lease that is dropped without
    :meth:`release` stays held until the process ends (its file descriptor is not closed by
    garbage collection, on purpose).
    """

    def __init__(self, domain_id: int, fd: int, path: str):
        self.domain_id = domain_id
        self.path = path
        self._fd: int | None = fd

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        """Give the id back (idempotent)."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)  # closing the only descriptor drops the flock

    def __enter__(self) -> 'DomainLease':
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def __repr__(self) -> str:
        return f'DomainLease(domain_id={self.domain_id}, held={self.held})'


def claim_domain_id(ids: Iterable[int] = DOMAIN_IDS, *, lock_dir: str | None = None,
                    rng: random.Random | None = None) -> DomainLease:
    """Lease a domain id that no other cooperating process on this machine holds.

    Tries ``ids`` (0 is always skipped) from a random starting point and takes the first whose
    lock file can be ``flock``-ed exclusively without blocking.  Raises ``RuntimeError`` when
    every id is held.  Two leases in the same process also exclude each other.
    """
    candidates = [int(i) for i in ids if int(i) != 0]
    if not candidates:
        raise ValueError('no domain ids to choose from')
    lock_dir = lock_dir or domain_lock_dir()
    try:
        os.mkdir(lock_dir, 0o777)
        os.chmod(lock_dir, 0o1777)  # sticky, world-writable: other users' runs share it
    except FileExistsError:
        pass
    except PermissionError:
        pass  # someone else's directory: we may still open existing lock files below
    start = (rng or random).randrange(len(candidates))
    for k in range(len(candidates)):
        domain_id = candidates[(start + k) % len(candidates)]
        path = os.path.join(lock_dir, f'domain-{domain_id}.lock')
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        except PermissionError:
            try:
                fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
            except OSError:
                continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # BlockingIOError: held by someone else
            os.close(fd)
            continue
        try:  # who holds it, for humans looking at the lock dir
            os.ftruncate(fd, 0)
            os.pwrite(fd, f'{os.getpid()} {" ".join(sys.argv)[:200]}\n'.encode(), 0)
        except OSError:
            pass
        return DomainLease(domain_id, fd, path)
    raise RuntimeError(f'every ROS domain id in {candidates[0]}..{candidates[-1]} is leased '
                       f'(lock files in {lock_dir})')


def ros_env(domain_id: int, base: Mapping[str, str] | None = None, *,
            log_dir: str | None = None) -> dict[str, str]:
    """Environment for a process that must talk only to its own domain on this host.

    ``base`` defaults to ``os.environ``.  Sets ``ROS_DOMAIN_ID`` and
    ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``; drops ``ROS_LOCALHOST_ONLY`` (deprecated,
    conflicts with the range), static peers and discovery-server settings; makes Python and
    rcutils output unbuffered and uncoloured so a log file is complete even after a kill;
    ``log_dir`` (optional) becomes ``ROS_LOG_DIR`` for the rcl log files.
    """
    env = dict(os.environ if base is None else base)
    for key in _ROS_ENV_REMOVE:
        env.pop(key, None)
    env['ROS_DOMAIN_ID'] = str(int(domain_id))
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['PYTHONUNBUFFERED'] = '1'
    env['PYTHONFAULTHANDLER'] = '1'          # tracebacks on segfault/abort
    env['PYTHONIOENCODING'] = 'utf-8'
    env['RCUTILS_LOGGING_BUFFERED_STREAM'] = '0'
    env['RCUTILS_COLORIZED_OUTPUT'] = '0'
    if log_dir is not None:
        env['ROS_LOG_DIR'] = str(log_dir)
    return env


@contextlib.contextmanager
def environ(changes: Mapping[str, str], remove: Iterable[str] = (), restore: Iterable[str] = ()):
    """This process's os.environ with ``changes`` set and ``remove`` unset inside the block; those keys
    and ``restore`` (keys the block may set itself) are as they were after it."""
    keys = {*changes, *remove, *restore}
    saved = {k: os.environ.get(k) for k in keys}
    os.environ.update(changes)
    for k in remove:
        os.environ.pop(k, None)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
