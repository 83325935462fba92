"""Process lifetime for everything that starts node processes (isolation: tools/domains.py, whose
names are exported here too, so one import serves a caller that starts nodes).

Used by the ``flexsat sil`` command, the tests and the benchmarks.  Pure standard library
(no rclpy import), Linux/POSIX only.

Lifetime
    :class:`ManagedProcess` runs one command in its own session / process group with its output
    in a file, and stops the *whole group* (SIGINT, then SIGTERM, then SIGKILL).
    :class:`ProcessSet` is a context manager that stops every process it started when the block
    ends (normally or by an exception).  Every started process is also stopped at interpreter
    exit (``atexit``), on SIGTERM/SIGHUP of this process (once a ProcessSet is made in the main
    thread), and, for the direct child, by the kernel when this process dies even by SIGKILL
    (``PR_SET_PDEATHSIG``).

Example::

    with claim_domain_id() as lease, ProcessSet(env=ros_env(lease.domain_id)) as procs:
        plant = procs.start_node('plant', ['--ros-args', '--params-file', 'config/A1.yaml'])
        ...
    # every process is gone here
"""
from __future__ import annotations

import atexit
import ctypes
import fcntl
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from typing import Iterable, Mapping, Sequence

from .. import interface
from .domains import DOMAIN_IDS, DomainLease, claim_domain_id, domain_lock_dir, ros_env  # noqa: F401
__all__ = [
    'DOMAIN_IDS', 'DomainLease', 'claim_domain_id', 'domain_lock_dir', 'ros_env', 'node_command',
    'ManagedProcess', 'ProcessSet', 'stop_processes', 'NODES',
]

#: Our programs: node name -> module run with ``python -m``, and the ``flexsat`` command.
NODES = {**interface.NODES, 'flexsat': 'flexsat_ros.tools.cli'}

DEFAULT_STOP_TIMEOUT = 5.0   # seconds per phase (SIGINT, then SIGTERM)
_KILL_TIMEOUT = 2.0          # seconds to wait for reaping after SIGKILL


def node_command(module_or_exe: str, args: Sequence[str] = ()) -> list[str]:
    """Command line that starts one of our programs with this interpreter (no PATH lookup).

    ``'plant'`` (any key of :data:`NODES`) -> ``[sys.executable, '-m', 'flexsat_ros.nodes.plant',
    *args]``; a dotted module name -> ``python -m`` that module; a path (contains ``/``) -> that
    executable itself.
    """
    if module_or_exe in NODES:
        return [sys.executable, '-m', NODES[module_or_exe], *args]
    if os.sep in module_or_exe:
        return [module_or_exe, *args]
    if '.' in module_or_exe:
        return [sys.executable, '-m', module_or_exe, *args]
    raise ValueError(f'unknown node {module_or_exe!r}: expected one of {sorted(NODES)}, '
                     'a dotted module name or a path')


# --------------------------------------------------------------------------------------------
# Processes

def _load_prctl():
    if not sys.platform.startswith('linux'):
        return None
    try:
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


_PRCTL = _load_prctl()
_PR_SET_PDEATHSIG = 1


def _pdeathsig_preexec(parent: int):
    """preexec_fn asking the kernel to SIGKILL the child when its parent thread dies."""
    def preexec():
        _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGKILL))
        if os.getppid() != parent:   # parent already gone before prctl took effect
            os.kill(os.getpid(), signal.SIGKILL)
    return preexec


_live: set['ManagedProcess'] = set()   # started and not yet known to be fully stopped
_live_lock = threading.RLock()


def _group_alive(pgid: int) -> bool:
    """True while any non-zombie process is in process group ``pgid``."""
    try:
        entries = os.listdir('/proc')
    except OSError:
        entries = None
    if entries is None:  # no /proc: a zombie member counts as alive here
        try:
            os.killpg(pgid, 0)
            return True
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
    for entry in entries:
        if not entry.isdigit():
            continue
        try:
            with open(f'/proc/{entry}/stat', 'rb') as f:
                stat = f.read()
        except OSError:
            continue
        fields = stat[stat.rfind(b')') + 2:].split()  # state ppid pgrp ...
        if len(fields) >= 3 and int(fields[2]) == pgid and fields[0] not in (b'Z', b'X'):
            return True
    return False


class ManagedProcess:
    """One command in its own session and process group, output merged into one file.

    ``log``: path of the output file (truncated), or None for an anonymous temporary file;
    either way :meth:`output` returns what the process wrote so far.  Nothing is piped, so a
    chatty process can never block on a full pipe.  ``die_with_parent`` (Linux): the kernel
    SIGKILLs the child if the thread that started it dies (so start processes from the main
    thread, or from a thread that outlives them).
    """

    def __init__(self, cmd: Sequence[str], *, name: str | None = None,
                 env: Mapping[str, str] | None = None, cwd: str | None = None,
                 log: str | os.PathLike | None = None, die_with_parent: bool = True):
        self.cmd = [str(c) for c in cmd]
        self.name = name or os.path.basename(self.cmd[0])
        self.env = dict(env) if env is not None else None
        self.cwd = cwd
        self.log_path = os.fspath(log) if log is not None else None
        self.die_with_parent = die_with_parent
        self._popen: subprocess.Popen | None = None
        self._out_fd: int | None = None

    # -- starting
    def start(self) -> 'ManagedProcess':
        if self._popen is not None:
            raise RuntimeError(f'{self.name} already started')
        if self.log_path is not None:
            fd = os.open(self.log_path, os.O_RDWR | os.O_CREAT | os.O_TRUNC | os.O_APPEND
                         | os.O_CLOEXEC, 0o644)
        else:
            with tempfile.TemporaryFile() as tmp:
                fd = os.dup(tmp.fileno())
            fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) | os.O_APPEND)
        # O_APPEND: the child's writes always land at the end, whatever we do with pread.
        self._out_fd = fd
        try:
            self._popen = subprocess.Popen(
                self.cmd, stdin=subprocess.DEVNULL, stdout=fd, stderr=subprocess.STDOUT,
                env=self.env, cwd=self.cwd, close_fds=True, start_new_session=True,
                preexec_fn=(_pdeathsig_preexec(os.getpid())
                            if self.die_with_parent and _PRCTL else None))
        except BaseException:
            os.close(fd)
            self._out_fd = None
            raise
        with _live_lock:
            _live.add(self)
        return self

    # -- state
    @property
    def started(self) -> bool:
        return self._popen is not None

    @property
    def pid(self) -> int | None:
        return self._popen.pid if self._popen else None

    @property
    def returncode(self) -> int | None:
        """Exit status of the group leader (negative: killed by that signal), None if running."""
        return self._popen.poll() if self._popen else None

    @property
    def running(self) -> bool:
        return self._popen is not None and self._popen.poll() is None

    def _leader_running(self) -> bool:
        """The leader has not exited yet (exited = reaped, or reapable: a zombie whose threads
        are all gone; a multi-threaded leader shows 'Z' before that)."""
        if self._popen.poll() is not None:
            return False
        try:  # poll() also says None while another thread holds Popen's lock: ask the kernel
            info = os.waitid(os.P_PID, self._popen.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
        except ChildProcessError:   # reaped meanwhile by a concurrent poll()/wait()
            return False
        return info is None

    def _busy(self) -> bool:
        """Leader still running, or anything left in its process group."""
        if self._popen is None:
            return False
        return self._leader_running() or _group_alive(self._popen.pid)

    def _reap(self, timeout: float) -> None:
        if self._popen is not None and not self._leader_running():
            try:
                self._popen.wait(timeout)  # returns at once unless another thread holds the lock
            except subprocess.TimeoutExpired:
                pass

    def wait(self, timeout: float | None = None) -> int:
        """Wait for the leader to exit; raises ``subprocess.TimeoutExpired`` after ``timeout``."""
        if self._popen is None:
            raise RuntimeError(f'{self.name} not started')
        if timeout is not None:
            return self._popen.wait(timeout)
        while True:  # short waits keep us interruptible and the Popen lock free
            try:
                return self._popen.wait(1.0)
            except subprocess.TimeoutExpired:
                pass

    # -- output
    def output(self, errors: str = 'replace') -> str:
        """Everything the process wrote to stdout and stderr so far."""
        fd = self._out_fd
        if fd is None:
            if self.log_path and os.path.exists(self.log_path):
                with open(self.log_path, 'rb') as f:
                    return f.read().decode('utf-8', errors)
            return ''
        size = os.fstat(fd).st_size
        chunks, offset = [], 0
        while offset < size:
            chunk = os.pread(fd, size - offset, offset)
            if not chunk:
                break
            chunks.append(chunk)
            offset += len(chunk)
        return b''.join(chunks).decode('utf-8', errors)

    def wait_for_output(self, text: str, timeout: float = 10.0) -> bool:
        """Poll :meth:`output` until it contains ``text``; False on timeout or early exit."""
        deadline = time.monotonic() + timeout
        while True:
            if text in self.output():
                return True
            if not self.running or time.monotonic() > deadline:
                return text in self.output()
            time.sleep(0.02)

    # -- stopping
    def send_signal(self, sig: int) -> None:
        """Send ``sig`` to the whole process group (no-op when it is gone)."""
        if self._popen is None:
            return
        try:
            os.killpg(self._popen.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def stop(self, timeout: float = DEFAULT_STOP_TIMEOUT) -> int | None:
        """SIGINT the group, then SIGTERM, then SIGKILL, waiting ``timeout`` s per phase.

        Returns the leader's exit status.  Idempotent.
        """
        stop_processes([self], timeout)
        return self.returncode

    def kill(self) -> int | None:
        """SIGKILL the whole group at once and reap the leader."""
        stop_processes([self], timeout=0.0)
        return self.returncode

    def close(self) -> None:
        """Stop (if needed) and close the output file; :meth:`output` still reads a named log."""
        self.stop()
        if self._out_fd is not None:
            os.close(self._out_fd)
            self._out_fd = None

    def __del__(self):
        fd, self._out_fd = getattr(self, '_out_fd', None), None
        if fd is not None:
            try:
                os.close(fd)
            except OSError:
                pass

    def __repr__(self) -> str:
        state = 'not started' if self._popen is None else (
            'running' if self.returncode is None else f'exited {self.returncode}')
        return f'<ManagedProcess {self.name} pid={self.pid} {state}>'


def stop_processes(procs: Iterable[ManagedProcess], timeout: float = DEFAULT_STOP_TIMEOUT) -> None:
    """Stop several processes together: SIGINT all groups, wait up to ``timeout``, SIGTERM the
    rest, wait up to ``timeout``, SIGKILL the rest.  ``timeout=0`` goes straight to SIGKILL.

    A process counts as stopped when its leader has been reaped and nothing (but zombies) is
    left in its process group, so grandchildren that outlive their parent are caught too.
    """
    procs = [p for p in procs if p.started]
    phases = [] if timeout <= 0 else [(signal.SIGINT, timeout), (signal.SIGTERM, timeout)]
    phases.append((signal.SIGKILL, _KILL_TIMEOUT))
    for sig, wait_s in phases:
        busy = [p for p in procs if p._busy()]
        if not busy:
            break
        for p in busy:
            p.send_signal(sig)
        deadline = time.monotonic() + wait_s
        delay = 0.005
        while busy and time.monotonic() < deadline:
            time.sleep(delay)
            delay = min(delay * 2, 0.05)
            busy = [p for p in busy if p._busy()]
    for p in procs:
        p._reap(_KILL_TIMEOUT)
    with _live_lock:
        for p in procs:
            if not p._busy():
                _live.discard(p)


def _stop_all_live(timeout: float = DEFAULT_STOP_TIMEOUT) -> None:
    with _live_lock:
        procs = list(_live)
    if procs:
        stop_processes(procs, timeout)


atexit.register(_stop_all_live)


# SIGTERM / SIGHUP: stop our children, then let the previous disposition act (default: die).
_HANDLED_SIGNALS = (signal.SIGTERM, signal.SIGHUP)
_previous_handlers: dict[int, object] = {}


def _on_fatal_signal(signum, frame):
    _stop_all_live(min(DEFAULT_STOP_TIMEOUT, 2.0))
    previous = _previous_handlers.get(signum, signal.SIG_DFL)
    if callable(previous):
        previous(signum, frame)
        return
    signal.signal(signum, signal.SIG_DFL)
    os.kill(os.getpid(), signum)


def _install_signal_handlers() -> None:
    """Install :func:`_on_fatal_signal` once, in the main thread, over SIG_DFL or a Python
    handler (which it then chains to); an ignored signal stays ignored."""
    if threading.current_thread() is not threading.main_thread():
        return
    for sig in _HANDLED_SIGNALS:
        current = signal.getsignal(sig)
        if current is _on_fatal_signal or current in (signal.SIG_IGN, None):
            continue
        _previous_handlers[sig] = current
        signal.signal(sig, _on_fatal_signal)


class ProcessSet:
    """Starts processes and guarantees they are all stopped when the ``with`` block ends.

    ``env``: default environment of every process (normally :func:`ros_env`); ``log_dir``:
    when given, each process writes ``<log_dir>/<name>.log``; ``stop_timeout``: seconds per
    stop phase.  Leaving the block (normally, by an exception or Ctrl-C) stops all processes
    together; so do interpreter exit and SIGTERM/SIGHUP of this process.
    """

    def __init__(self, *, env: Mapping[str, str] | None = None,
                 log_dir: str | os.PathLike | None = None,
                 stop_timeout: float = DEFAULT_STOP_TIMEOUT, handle_signals: bool = True):
        self.env = dict(env) if env is not None else None
        self.log_dir = os.fspath(log_dir) if log_dir is not None else None
        self.stop_timeout = stop_timeout
        self._procs: list[ManagedProcess] = []
        if handle_signals:
            _install_signal_handlers()

    def start(self, cmd: Sequence[str], *, name: str | None = None,
              env: Mapping[str, str] | None = None, cwd: str | None = None,
              log: str | os.PathLike | None = None, die_with_parent: bool = True
              ) -> ManagedProcess:
        """Start ``cmd`` as a :class:`ManagedProcess` owned by this set."""
        name = self._unique(name or os.path.basename(str(cmd[0])))
        if log is None and self.log_dir is not None:
            os.makedirs(self.log_dir, exist_ok=True)
            log = os.path.join(self.log_dir, f'{name}.log')
        proc = ManagedProcess(cmd, name=name, env=env if env is not None else self.env,
                              cwd=cwd, log=log, die_with_parent=die_with_parent)
        self._procs.append(proc)
        return proc.start()

    def start_node(self, node: str, args: Sequence[str] = (), *, name: str | None = None,
                   **kwargs) -> ManagedProcess:
        """Start one of our programs via :func:`node_command`."""
        return self.start(node_command(node, args), name=name or node.rsplit('.', 1)[-1],
                          **kwargs)

    def _unique(self, name: str) -> str:
        taken = {p.name for p in self._procs}
        if name not in taken:
            return name
        k = 2
        while f'{name}-{k}' in taken:
            k += 1
        return f'{name}-{k}'

    @property
    def processes(self) -> list[ManagedProcess]:
        return list(self._procs)

    def exited(self) -> list[ManagedProcess]:
        """Processes whose leader has already exited (e.g. crashed nodes)."""
        return [p for p in self._procs if p.started and not p.running]

    def stop(self, timeout: float | None = None) -> dict[str, int | None]:
        """Stop every process together; returns ``{name: returncode}``.  Idempotent."""
        stop_processes(self._procs, self.stop_timeout if timeout is None else timeout)
        return {p.name: p.returncode for p in self._procs}

    def __enter__(self) -> 'ProcessSet':
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def __iter__(self):
        return iter(list(self._procs))

    def __len__(self) -> int:
        return len(self._procs)
