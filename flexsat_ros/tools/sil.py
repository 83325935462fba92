"""`flexsat sil`: start, watch and stop a node set as processes, the way a launch file would.

One run: claim a ROS domain of its own (localhost discovery), write the run's resolved parameters to one
params file every node reads (in the run's log directory), start the recorder and wait until it is
subscribed, then reference, controller and plant; show progress (sim time, real-time factor) from the
plant's /diagnostics; when the plant has flown ``duration`` stop the others (the recorder last, so it
finalizes the bag), then print the same summary as `flexsat sim`, computed from the bag.
Ctrl-C, a node dying, or any error stops every process; the bag stays readable.
"""
from __future__ import annotations

import datetime
import json
import os
import re
import sys
import tempfile
import time

import yaml

from .. import params
from .processes import ProcessSet, claim_domain_id, ros_env

RECORDER_READY = 'recording'
START_TIMEOUT = 30.0      # s for a node to come up


class SilError(Exception):
    """A run that could not complete: printed as one line with the failing node's last output."""


def params_yaml(values: dict) -> str:
    """The run's values as a ROS 2 parameter file, one section per node."""
    doc = {}
    for p in params.TABLE:
        if p.node in params.NODES:
            doc.setdefault(p.node, {'ros__parameters': {}})['ros__parameters'][p.name] = values[p.name]
    return yaml.safe_dump(doc, sort_keys=False)


def default_bag_dir(case: str, root: str = 'bags') -> str:
    stamp = datetime.datetime.now().strftime('%Y%m%d-%H%M%S')
    return os.path.join(root, f'{case}_{stamp}')


def parse_status(text: str) -> dict:
    """The plant's 'run complete: key=value, ...' line as a dict of numbers."""
    match = re.search(r'run complete: (.*)', text)
    if not match:
        return {}
    out = {}
    for item in match.group(1).split(', '):
        key, _, value = item.partition('=')
        try:
            out[key] = int(value)
        except ValueError:
            try:
                out[key] = float(value)
            except ValueError:
                out[key] = value == 'True' if value in ('True', 'False') else value
    return out


class Progress:
    """Watches /diagnostics in this process (its own rclpy context) and prints one status line."""

    def __init__(self, domain_id: int, stream, duration: float):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.signals import SignalHandlerOptions

        self._rclpy = rclpy
        self.stream = stream
        self.duration = duration
        self.context = Context()
        os.environ.update(ros_env(domain_id, base={}))
        # Ctrl-C stays a KeyboardInterrupt for run_sil to stop the processes, not an rclpy shutdown.
        rclpy.init(context=self.context, args=[], signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node('flexsat_sil', context=self.context,
                                      enable_rosout=False, start_parameter_services=False)
        self.last: dict = {}
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 10)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _on_diag(self, msg):
        for status in msg.status:
            if status.name == 'flexsat plant':
                self.last = {kv.key: kv.value for kv in status.values}
                self._show()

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
        self.executor.spin_once(timeout_sec=0.2)

    def close(self) -> None:
        if self.stream is not None and self.last and self.stream.isatty():
            self.stream.write('\n')
        self.executor.shutdown()
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.context)


def run_sil(values: dict, bag_dir: str, *, record: bool = True, progress=sys.stderr,
            log_dir: str | None = None, case: str = '') -> dict:
    """Fly one run over ROS 2. Returns the plant's final counters plus 'bag', 'domain_id', 'logs'."""
    if record and os.path.exists(bag_dir):
        raise SilError(f'bag directory {bag_dir} exists; choose another with --bag')
    bag_parent = os.path.dirname(os.path.abspath(bag_dir))
    os.makedirs(bag_parent, exist_ok=True)
    log_dir = log_dir or tempfile.mkdtemp(prefix='flexsat_sil_')
    run_file = os.path.join(log_dir, 'run_params.yaml')
    with open(run_file, 'w') as f:
        f.write(params_yaml(values))
    node_args = ['--ros-args', '--params-file', run_file]

    with claim_domain_id() as lease, ProcessSet(env=ros_env(lease.domain_id), log_dir=log_dir) as procs:
        watch = None
        try:
            if record:
                rec = procs.start_node('recorder', [*node_args, '-p', f'bag:={bag_dir}',
                                                    '-p', f'run_params_file:={run_file}',
                                                    '-p', f'run_case:={case}'])
                if not rec.wait_for_output(RECORDER_READY, START_TIMEOUT):
                    raise SilError(f'recorder did not start: {_tail(rec.output())}')
            procs.start_node('reference', node_args)
            procs.start_node('controller', node_args)
            plant = procs.start_node('plant', [*node_args, '-p', f'min_subscribers:={2 if record else 1}'])
            watch = Progress(lease.domain_id, progress, values['duration'])
            while plant.running:
                watch.poll()
                for proc in procs.exited():
                    if proc is not plant:
                        raise SilError(f'{proc.name} exited with status {proc.returncode}: '
                                       f'{_tail(proc.output())}')
            if plant.returncode != 0:
                raise SilError(f'plant exited with status {plant.returncode}: {_tail(plant.output())}')
            status = parse_status(plant.output())
        finally:
            if watch is not None:
                watch.close()
            # The loop nodes first, the recorder last: it must see everything, then finalize.
            for proc in procs.processes:
                if not record or proc is not rec:
                    proc.stop()
            procs.stop()
        if record and rec.returncode != 0:
            raise SilError(f'recorder exited with status {rec.returncode}: {_tail(rec.output())}')
        status.update(bag=bag_dir if record else None, domain_id=lease.domain_id, logs=log_dir)
        return status


def _tail(text: str, lines: int = 5) -> str:
    return ' | '.join(text.strip().splitlines()[-lines:]) or '(no output)'


# --- the `flexsat sil` subcommand ------------------------------------------------------------------
def add_arguments(p) -> None:
    p.add_argument('--params-file', help='ROS 2 parameter file, e.g. config/A1.yaml')
    p.add_argument('-p', dest='assignments', action='append', default=[], metavar='NAME:=VALUE',
                   help='set one parameter (repeatable)')
    p.add_argument('--mode', choices=('lockstep', 'realtime'), help='clock_mode of the plant')
    p.add_argument('--bag', help='bag directory to write (default bags/<case>_<timestamp>)')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.add_argument('--plot', metavar='FILE.png', help='write the paper-style figure')


def run(a) -> int:
    from ..bag import run as bag_run
    from . import report
    assignments = list(a.assignments) + ([f'clock_mode:={a.mode}'] if a.mode else [])
    values = params.resolve(a.params_file, assignments)
    case = params.case_name(a.params_file)
    bag_dir = a.bag or default_bag_dir(case)
    if os.path.exists(bag_dir):
        print(f'flexsat sil: error: bag directory {bag_dir} exists; choose another with --bag',
              file=sys.stderr)
        return 2
    stream = None if a.json else sys.stderr
    if stream:
        print(f'flexsat sil: case {case}, {values["clock_mode"]}, N = {values["num_modes"]}, '
              f'{values["rate_hz"]:g} Hz, {values["duration"]:g} s; bag {bag_dir}', file=stream)
    log_dir = tempfile.mkdtemp(prefix='flexsat_sil_')
    if stream:
        print(f'node logs in {log_dir}', file=stream)
    t0 = time.monotonic()
    try:
        status = run_sil(values, bag_dir, progress=stream, log_dir=log_dir, case=case)
    except SilError as exc:
        print(f'flexsat sil: error: {exc}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f'\nflexsat sil: interrupted; every process stopped, bag (partial) at {bag_dir}',
              file=sys.stderr)
        return 130
    tr, _ = bag_run.load(bag_dir)
    m = report.metrics(tr)
    if a.plot:
        report.plot(tr, a.plot, title=f'flexsat sil {case} ({values["clock_mode"]})')
    run_keys = {k: status.get(k) for k in ('cycles', 'real_time_factor', 'wall_time', 'timeouts',
                                            'resends', 'missed_deadlines', 'rejected_nonfinite',
                                            'clamped', 'torque_age_p50_us', 'torque_age_p99_us',
                                            'torque_age_max_us') if k in status}
    if a.json:
        print(json.dumps({'case': case, 'mode': values['clock_mode'], **m, **run_keys, 'bag': bag_dir,
                          'logs': status['logs'],
                          **({'plot': a.plot} if a.plot else {})}))
    else:
        print(f'flexsat sil: {status.get("cycles")} cycles in {time.monotonic() - t0:.1f} s '
              f'(real-time factor {status.get("real_time_factor")}), timeouts {status.get("timeouts")}')
        print(report.summary_text(m, case))
        print(f'bag: {bag_dir}')
        if a.plot:
            print(f'figure: {a.plot}')
    return 0
