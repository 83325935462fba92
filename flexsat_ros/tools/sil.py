"""`flexsat sil`: start, watch and stop a node set as processes, the way a launch file would.

One run: claim a ROS domain of its own (localhost discovery), write the run's resolved parameters to one
params file every node reads (in the run's log directory), start the recorder and wait until it is
subscribed, then reference, controller and plant; show progress (sim time, real-time factor) from the
plant's /diagnostics; when the plant has flown ``duration`` stop the others (the recorder last, so it
finalizes the bag), then print the same summary as `flexsat sim`, computed from the bag.
Ctrl-C, a node dying, or any error stops every process; the bag stays readable.

Exit status of `flexsat sil`: 0 a healthy run recorded whole; 1 the run flew but is unhealthy or the recorder
lost messages (reasons on stderr, the summary and its JSON still printed); 2 bad input, before anything
starts; 3 the run could not be flown (a node did not start or died, namespaces refused); 130 interrupted.
"""
from __future__ import annotations

import contextlib
import datetime
import json
import os
import shutil
import sys
import tempfile
import time

import yaml

from .. import interface, params
from ..signals import signals_deferred
from . import netns
from .domains import environ
from .processes import ProcessSet, claim_domain_id, node_command, ros_env

RECORDER_READY = 'recording'
RUN_KEYS = ('cycles', 'real_time_factor', 'wall_time', 'timeouts', 'resends', 'missed_deadlines', 'clamped',
            'healthy', 'reasons')
START_TIMEOUT = 60.0      # s for a node to come up, and for the plant to find its peers
EXIT_UNHEALTHY, EXIT_USAGE, EXIT_FAILED, EXIT_INTERRUPTED = 1, 2, 3, 130


class SilError(Exception):
    """A run that could not complete: printed as one line with the failing node's last output."""


class RecordingLost(SilError):
    """The run flew to its end but the recorder lost messages (its exit status 1). ``status``: what run_sil
    returns, its 'lost' naming each topic's counts."""

    def __init__(self, status: dict):
        super().__init__(status)
        self.status = status

    def __str__(self) -> str:
        return lost_text(self.status['lost'])


def lost_text(lost: dict) -> str:
    return 'the recorder lost messages: ' + '; '.join(f'{topic}: {n["lost"]} lost of {n["published"]} published'
                                                      for topic, n in lost.items())


def lost_messages(bag_dir: str) -> dict:
    """{topic: {'lost', 'published'}} of each topic the bag's recorder counted a loss on."""
    from ..bag import BagReader
    from ..bag.run import lossy_topics
    with BagReader(bag_dir) as reader:
        lossy = lossy_topics(reader.custom_data)
    return {t: {'lost': c['lost'], 'published': c.get('published')} for t, c in sorted(lossy.items())}


class NodeLogs:
    """Where a run's node logs go: ``keep`` (a directory made for them, always kept), else a temporary
    directory that :meth:`done` removes after a clean run and keeps otherwise."""

    def __init__(self, keep: str | None = None):
        if keep:
            os.makedirs(keep)
        self.path = keep or tempfile.mkdtemp(prefix='flexsat_sil_')
        self.temporary = not keep

    def done(self, clean: bool) -> str | None:
        """The directory, or None when it was removed."""
        if self.temporary and clean:
            shutil.rmtree(self.path, ignore_errors=True)
            return None
        return self.path


def params_yaml(values: dict) -> str:
    """The run's values as a ROS 2 parameter file, one '/**/node' section per node (any namespace)."""
    doc = {}
    for p in params.TABLE:
        if p.node in params.NODES:
            section = doc.setdefault(f'/**/{p.node}', {'ros__parameters': {}})
            section['ros__parameters'][p.name] = values[p.name]
    return yaml.safe_dump(doc, sort_keys=False)


def node_arguments(run_file: str, *, bag_dir: str | None = None, case: str = '',
                   watchers: int = 0) -> dict[str, list[str]]:
    """Each node's command-line arguments in a run, in start order: the recorder (when ``bag_dir``
    is given), then the loop nodes. `flexsat sil` and launch/sil.launch.py both start these.
    ``watchers``: measurement subscribers beside the controller and recorder the plant waits for."""
    args = ['--ros-args', '--params-file', run_file]
    out = {}
    if bag_dir is not None:
        out['recorder'] = [*args, '-p', f'bag:={bag_dir}', '-p', f'run_params_file:={run_file}',
                           '-p', f"run_case:='{case}'"]
    for node in interface.LOOP_NODES:
        out[node] = list(args)
    out['plant'] += ['-p', f'min_subscribers:={1 + (bag_dir is not None) + watchers}']
    return out


def default_bag_dir(case: str, root: str = 'bags') -> str:
    stamp = datetime.datetime.now().strftime('%Y%m%d-%H%M%S')
    return os.path.join(root, f'{case}_{stamp}')


class Progress:
    """Watches /diagnostics in this process (its own rclpy context): keeps each node's last status
    (interface.status_values) and prints one progress line from the plant's; and the run id the plant
    publishes when it starts (interface.RUN)."""

    def __init__(self, domain_id: int | None, stream, duration: float):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.signals import SignalHandlerOptions
        from std_msgs.msg import Header

        from ..nodes.fastdds import PROFILE_VARS, use_fastdds_profile
        from ..nodes.qos import LATCHED_QOS

        self._rclpy = rclpy
        self.stream = stream
        self.duration = duration
        self.context = Context()

        # Ctrl-C stays a KeyboardInterrupt for run_sil to stop the processes, not an rclpy shutdown.
        # The run's isolation (domain None: this process's environment is the run's) holds while the
        # participant is made; os.environ is then as it was, so a caller flying several runs in one
        # process (tests, campaigns) keeps its own domain.
        with environ({} if domain_id is None else ros_env(domain_id, base={}), restore=PROFILE_VARS):
            use_fastdds_profile()
            rclpy.init(context=self.context, args=[], signal_handler_options=SignalHandlerOptions.NO)
            self.node = rclpy.create_node('flexsat_sil', context=self.context,
                                          enable_rosout=False, start_parameter_services=False)
        self.last: dict = {}                   # the plant's last status
        self.run_id = ''                       # '' until the plant has started a run
        self.nodes: dict[str, dict] = {}       # node -> its last status
        self._said: set[tuple[str, str]] = set()
        self._names = {interface.status_name(n): n for n in interface.LOOP_NODES}
        self.node.create_subscription(DiagnosticArray, interface.DIAGNOSTICS.name, self._on_diag,
                                      interface.DIAGNOSTICS_QOS_DEPTH)
        self.node.create_subscription(Header, interface.RUN.name, self._on_run, LATCHED_QOS)
        # Counted among the plant's measurement subscribers, so the plant starts only once this node is
        # matched: its final status then reaches us however short the run.
        from sensor_msgs.msg import JointState
        self.node.create_subscription(JointState, interface.MEASUREMENT.name, lambda msg: None, 1, raw=True)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _on_run(self, msg):
        self.run_id = msg.frame_id

    def _on_diag(self, msg):
        for status in msg.status:
            node = self._names.get(status.name)
            if node is not None:
                self.nodes[node] = interface.status_values(status)
                self._say(node, self.nodes[node])
            if node == 'plant':
                self.last = self.nodes[node]
                self._show()

    def started(self, timeout: float) -> bool:
        """Whether the plant has started a run (its id arrived), waiting for that at most ``timeout``."""
        deadline = time.monotonic() + timeout
        while not self.run_id and time.monotonic() < deadline:
            self.poll()
        return bool(self.run_id)

    def final(self, timeout: float = 5.0) -> dict:
        """The plant's final status (done, or failed with reasons): waits for it at most ``timeout``."""
        deadline = time.monotonic() + timeout
        while not (self.last.get('done') or self.last.get('reasons')) and time.monotonic() < deadline:
            self.poll()
        return self.last

    def reasons(self) -> list[str]:
        """Why the run is not to be trusted, from every node's last status ([] if healthy)."""
        out = []
        for node, st in sorted(self.nodes.items()):
            if st.get('level', 0) >= 2 or st.get('healthy') is False:
                out += [f'{node}: {r}' for r in str(st.get('reasons', st.get('message'))).split('; ')]
        if not self.last.get('done'):
            out.append('plant: the run did not complete')
        return out

    def _say(self, node: str, st: dict) -> None:
        """A node's reasons for distrust (foreign traffic found in the graph, before the first sample too)
        printed as they appear, each once."""
        if self.stream is None or not (st.get('level', 0) >= 2 or st.get('healthy') is False):
            return
        for reason in str(st.get('reasons') or '').split('; '):
            if reason and (node, reason) not in self._said:
                self._said.add((node, reason))
                lead = '\n' if self.stream.isatty() else ''    # off the progress line being rewritten
                self.stream.write(f'{lead}{node}: {reason}\n')
                self.stream.flush()

    def _show(self) -> None:
        if self.stream is None:
            return
        line = (f'  t = {float(self.last.get("sim_time", 0)):8.2f} / {self.duration:g} s   '
                f'real-time factor {float(self.last.get("real_time_factor", 0)):7.2f}   '
                f'timeouts {self.last.get("timeouts", 0)}')
        # One line rewritten in place on a terminal, one line per update in a log.
        self.stream.write('\r' + line if self.stream.isatty() else line + '\n')
        self.stream.flush()

    def poll(self) -> None:
        with signals_deferred():    # a Ctrl-C comes after the spin, as KeyboardInterrupt, not from rclpy
            self.executor.spin_once(timeout_sec=0.2)

    def close(self) -> None:
        if self.stream is not None and self.last and self.stream.isatty():
            self.stream.write('\n')
        self.executor.shutdown()
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.context)


def run_sil(values: dict, bag_dir: str, *, log_dir: str, record: bool = True, progress=sys.stderr,
            case: str = '', link: bool = False, hosts=None) -> dict:
    """Fly one run over ROS 2, the node logs and the run's params file in ``log_dir``. Returns the plant's
    final status (from /diagnostics) plus 'healthy', 'reasons', 'lost' (RecordingLost's, else {}), 'bag',
    'domain_id', 'logs'.

    ``link``: the controller's torque goes through the link node (values' link_* parameters).
    ``hosts``: a tools.netns.TwoHosts: each node runs in its host's namespace (no progress display:
    this process cannot see their DDS, so the health comes from the plant's exit status alone)."""
    if record and os.path.exists(bag_dir):
        raise SilError(f'bag directory {bag_dir} exists; choose another with --bag')
    bag_parent = os.path.dirname(os.path.abspath(bag_dir))
    os.makedirs(bag_parent, exist_ok=True)
    run_file = os.path.join(log_dir, 'run_params.yaml')
    with open(run_file, 'w') as f:
        f.write(params_yaml(values))
    node_args = node_arguments(run_file, bag_dir=bag_dir if record else None, case=case, watchers=1)

    args = {**node_args, 'link': [*node_args['reference'], *link_args(values)],
            'controller': [*node_args['controller'], *(LINK_REMAP if link else [])], 'watcher': []}
    loop = ('reference', *(('link',) if link else ()), 'controller', 'plant')
    with claim_domain_id() as lease, ProcessSet(env=ros_env(lease.domain_id), log_dir=log_dir) as procs:
        start = _starter(procs, hosts, values['duration'])
        rec = watch = None
        try:
            if record:
                rec = start('recorder', args['recorder'])
                if not rec.wait_for_output(RECORDER_READY, START_TIMEOUT):
                    raise SilError(f'recorder did not start: {_tail(rec.output())}')
            # The watcher is matched before the plant starts (it counts among its measurement
            # subscribers); across namespaces it runs as a process in the plant's.
            watch = Progress(lease.domain_id, progress, values['duration']) if hosts is None else \
                start('watcher', [])
            for node in loop:
                plant = start(node, args[node])
            status = _fly(procs, plant, watch)
        finally:
            if isinstance(watch, Progress):
                watch.close()
            # The loop nodes first, the recorder last: it must see everything, then finalize.
            for proc in procs.processes:
                if proc is not rec:
                    proc.stop()
            procs.stop()
        status.update(bag=bag_dir if record else None, domain_id=lease.domain_id, logs=log_dir, lost={})
        if record and rec.returncode == 1:      # the bag lost messages (nodes/recorder.py)
            raise RecordingLost(dict(status, lost=lost_messages(bag_dir)))
        if record and rec.returncode != 0:
            raise SilError(f'recorder exited with status {rec.returncode}: {_tail(rec.output())}')
        return status


def _starter(procs: ProcessSet, hosts, duration: float):
    """start(node, args) -> the process, on this host or in its host's namespace."""
    def start(node: str, args: list[str]):
        if hosts is None:
            return procs.start_node(node, args)
        host = hosts.host_of('plant' if node == 'watcher' else node)
        cmd = ([sys.executable, '-m', __name__, '--watch', str(duration)] if node == 'watcher'
               else node_command(node, args))
        return procs.start(hosts.command(host, cmd), name=node, env=hosts.env(host, procs.env))
    return start


def _fly(procs: ProcessSet, plant, watch) -> dict:
    """Wait for the plant's end; its final status and every node's reasons, from /diagnostics."""
    start_by, started = time.monotonic() + START_TIMEOUT, False
    while plant.running:
        watch.poll() if isinstance(watch, Progress) else time.sleep(0.2)
        if not started:
            started = bool(watch.run_id) if isinstance(watch, Progress) else RUN_STARTED in watch.output()
            if not started and time.monotonic() > start_by:
                raise SilError(f'the plant did not start within {START_TIMEOUT:g} s: '
                               f'{_tail(plant.output(), 2)}')
        for proc in procs.exited():
            if proc is not plant and proc is not watch:
                raise SilError(f'{proc.name} exited with status {proc.returncode}: {_tail(proc.output())}')
    if plant.returncode not in (0, 1):      # 1: the run ended unhealthy, with its reasons
        raise SilError(f'plant exited with status {plant.returncode}: {_tail(plant.output())}')
    if isinstance(watch, Progress):
        status = dict(watch.final(), reasons=watch.reasons())
    else:
        watch.wait(10.0)
        status = json.loads(watch.output().strip().splitlines()[-1])
    status['healthy'] = not status['reasons']
    return status


LINK_REMAP = ['-r', f'{interface.TORQUE.name}:={interface.LINK_TORQUE.name}']


def link_args(values: dict) -> list[str]:
    """The link node's parameters from the run's values, its mode the plant's clock_mode."""
    out = ['-p', f'link_mode:={values["clock_mode"]}']
    for p in params.TABLE:
        if p.node == 'link' and p.name != 'link_mode':
            # YAML 1.1 as the params file: 1e-05 would be a string, yaml writes 1.0e-05
            out += ['-p', f'{p.name}:={yaml.safe_dump(values[p.name]).splitlines()[0]}']
    return out


def _tail(text: str, lines: int = 5) -> str:
    return ' | '.join(text.strip().splitlines()[-lines:]) or '(no output)'


# --- the `flexsat sil` subcommand ------------------------------------------------------------------
def add_arguments(p) -> None:
    p.add_argument('--params-file', help='ROS 2 parameter file, e.g. config/A1.yaml')
    p.add_argument('-p', dest='assignments', action='append', default=[], metavar='NAME:=VALUE',
                   help='set one parameter (repeatable)')
    p.add_argument('--mode', choices=('lockstep', 'realtime'), help='clock_mode of the plant')
    p.add_argument('--bag', help='bag directory to write (default bags/<case>_<timestamp>)')
    p.add_argument('--logs', metavar='DIR',
                   help='keep each node\'s output and the run\'s params file in DIR (made; must not exist). '
                        'Without it they go to a temporary directory, removed after a healthy run whose '
                        'recording lost nothing, else kept and its path printed')
    p.add_argument('--json', action='store_true',
                   help='print one JSON object (also when the run is unhealthy or lost messages: "healthy", '
                        '"reasons", "lost" per topic, "logs" when kept)')
    p.add_argument('--plot', metavar='FILE.png', help='write the paper-style figure')
    p.add_argument('--link', action='store_true', help='route the torque through the link node (link_*)')
    p.add_argument('--two-hosts', action='store_true',
                   help='plant and controller in two network namespaces joined by a veth pair (root)')


def run(a) -> int:
    import rclpy  # noqa: F401  (a missing ROS install is found before any directory is made)

    from ..bag import run as bag_run
    from . import report
    a.plot = report.plot_path(a.plot)
    assignments = list(a.assignments) + ([f'clock_mode:={a.mode}'] if a.mode else [])
    values = params.resolve(a.params_file, assignments)
    case = params.case_name(a.params_file)
    bag_dir = a.bag or default_bag_dir(case)
    for what, path, option in (('bag', bag_dir, '--bag'), ('log', a.logs, '--logs')):
        if path and os.path.exists(path):
            print(f'flexsat sil: error: {what} directory {path} exists; choose another with {option}',
                  file=sys.stderr)
            return EXIT_USAGE
    try:
        logs = NodeLogs(a.logs)
    except OSError as exc:
        print(f'flexsat sil: error: --logs {a.logs}: {exc.strerror}', file=sys.stderr)
        return EXIT_USAGE
    stream = None if a.json else sys.stderr
    if stream:
        print(f'flexsat sil: case {case}, {values["clock_mode"]}, N = {values["num_modes"]}, '
              f'{values["rate_hz"]:g} Hz, {values["duration"]:g} s; bag {bag_dir}', file=stream)
        print(f'node logs in {logs.path}' + ('' if a.logs else ' (removed after a clean run)'), file=stream)
    t0 = time.monotonic()
    try:
        with (netns.TwoHosts() if a.two_hosts else contextlib.nullcontext()) as hosts:
            status = run_sil(values, bag_dir, progress=stream, log_dir=logs.path, case=case, link=a.link,
                             hosts=hosts)
    except RecordingLost as exc:
        status = exc.status
    except (SilError, netns.NamespaceError) as exc:
        print(f'flexsat sil: error: {exc}; node logs in {logs.done(False)}', file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print(f'\nflexsat sil: interrupted; every process stopped, bag (partial) at {bag_dir}, node logs in '
              f'{logs.done(False)}', file=sys.stderr)
        return EXIT_INTERRUPTED
    tr, _ = bag_run.load(bag_dir)
    m = report.metrics(tr)
    if a.plot:
        report.plot(tr, a.plot, title=f'flexsat sil {case} ({values["clock_mode"]})', case=case)
    clean = status['healthy'] and not status['lost']
    kept = logs.done(clean)
    run_keys = {k: v for k, v in status.items()
                if k in RUN_KEYS or k.startswith('fault.') or k.startswith('torque_age_')}
    if a.json:
        print(json.dumps({'case': case, 'mode': values['clock_mode'], **m, **run_keys, 'lost': status['lost'],
                          'bag': bag_dir, 'logs': kept, **({'plot': a.plot} if a.plot else {})}))
    else:
        print(f'flexsat sil: {status.get("cycles")} cycles in {time.monotonic() - t0:.1f} s '
              f'(real-time factor {status.get("real_time_factor")}), timeouts {status.get("timeouts")}')
        print(report.summary_text(m, case))
        print(f'bag: {bag_dir}')
        if a.plot:
            print(f'figure: {a.plot}')
    if not status['healthy']:
        print(f'flexsat sil: run unhealthy: {"; ".join(status["reasons"])}', file=sys.stderr)
    if status['lost']:
        print(f'flexsat sil: {lost_text(status["lost"])}', file=sys.stderr)
    if not clean and logs.temporary:
        print(f'flexsat sil: node logs kept in {kept}', file=sys.stderr)
    return 0 if clean else EXIT_UNHEALTHY


RUN_STARTED = 'run started:'


def watch_main(duration: float) -> int:
    """A run's status watcher as a process of its own (in a namespace of the run's): prints
    'run started: <run id>' when the plant starts, then the plant's final status and every node's reasons
    as one JSON line once the plant is done."""
    watch = Progress(None, None, duration)
    try:
        while not (watch.run_id or watch.last.get('reasons')):
            watch.poll()
        if watch.run_id:
            print(RUN_STARTED, watch.run_id, flush=True)
        while not (watch.last.get('done') or watch.last.get('reasons')):
            watch.poll()
        print(json.dumps({**watch.final(), 'reasons': watch.reasons()}), flush=True)
    finally:
        watch.close()
    return 0


if __name__ == '__main__' and sys.argv[1:2] == ['--watch']:
    sys.exit(watch_main(float(sys.argv[2])))
