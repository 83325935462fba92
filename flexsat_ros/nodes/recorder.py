"""The recorder node: writes the run's topics, serialized as they arrive, to a rosbag2 MCAP bag.

    ros2 run flexsat_ros recorder --bag DIR [--topics T ...] [--run-params FILE] [...]
    flexsat record --bag DIR ...
    python -m flexsat_ros.nodes.recorder --ros-args -p bag:=DIR -p run_params_file:=FILE

Subscriptions are raw (CDR bytes, never decoded), reliable, volatile, with a deep history
(``qos_depth``) so a burst never overflows them; they exist before anything else happens, and then
one line ``recording N topics to DIR`` is printed (``flexsat sil`` waits for it). Default topics:
every topic of :data:`flexsat_ros.interface.RECORDED_TOPICS` (loop topics, run start, /clock,
/diagnostics, /parameter_events, /rosout); ``topics`` lists others (``name`` or ``name:pkg/msg/Type``; an unknown type is taken from
the graph once a publisher appears).

Per message: log time = receive time (wall clock ns, the middleware's reception timestamp, so a
recorder busy for a moment does not shift it); publish time = the message's leading
builtin_interfaces/Time (every recorded type starts with a stamp; read from the CDR bytes after
the 4-byte encapsulation header), else the receive time.
A topic enters the bag with its first message, with the QoS its publishers offer (what ``ros2 bag``
records); topics that never got a message are added, with their publishers' QoS if any, at the end.

Start gate (``start_gate``, on by default): the lockstep plant starts when it has
``min_subscribers`` measurement subscribers, but it cannot know whether this recorder has matched
the *other* publishers (reference, torque, truth, controller state, clock); whatever they send
before that is lost to the bag. So the measurement subscription is created only once every other
recorded loop topic has a matched publisher, plus ``GATE_SETTLE`` for the publishers' side of
the match (which this node cannot observe), or after
``start_gate_timeout`` with a warning naming the unmatched topics. The plant then cannot start
before the recorder hears the whole loop.

Under Fast DDS (and no profile file of the user's) the recorder re-announces its participant
every 0.2 s instead of 3 s, so nodes started after it are heard at once (see use_fastdds_profile).

The open chunk is flushed every ``flush_period`` seconds, so SIGKILL loses at most that much.
SIGINT/SIGTERM: messages already received are drained, the bag is finalized, its path and
per-topic counts printed. ``run_params_file`` (a ROS params YAML with the run's resolved
parameters) and ``run_case`` are embedded in the bag metadata ``custom_data`` (keys
:data:`RUN_PARAMS_KEY`, :data:`RUN_CASE_KEY`) for `flexsat report` and `flexsat regress`.
Errors (bag exists, disk full, unreadable run params) are one line and exit status 2.
"""
from __future__ import annotations

import argparse
import datetime
import importlib
import os
import signal
import struct
import sys
import time

import rclpy
import rclpy.executors
import yaml
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType)
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from .. import bag as bagmod
from .. import interface as m
from .spin import command_line

RUN_PARAMS_KEY, RUN_CASE_KEY, RECORDER_KEY, LOST_KEY = m.BAG_RUN_PARAMS, m.BAG_CASE, m.BAG_RECORDER, m.BAG_LOST

#: Recorded by default: topic -> type name.
DEFAULT_TOPICS = dict(m.TOPIC_TYPES)

#: Loop topics the start gate waits for (those of them that are recorded).
GATE_TOPICS = (m.REFERENCE.name, m.TORQUE.name, m.TRUTH.name, m.CONTROLLER_STATE.name, m.CLOCK.name)
#: s after the last gate topic matched before subscribing to the measurement: we see a writer
#: before its node has necessarily seen our reader (the other half of the match); that node then
#: hears of us within our announcement period (0.2 s) and the endpoint exchange that follows.
GATE_SETTLE = 0.5
DRAIN_BATCH = 1000   # messages a callback takes from its subscription before yielding
BATCH_PAUSE = 0.002  # s the main loop pauses after a pass that recorded messages
DRAIN_IDLE = 0.2     # s without a new message that ends the drain after a stop signal
DRAIN_MAX = 20.0     # s at most spent draining (a second SIGINT/SIGTERM ends it at once)
ANNOUNCE_PERIOD = 0.2   # s: this participant re-announces itself this often (Fast DDS: 3 s)

_FASTDDS_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="flexsat_participant" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <leaseAnnouncement><sec>0</sec><nanosec>{announce_ns}</nanosec></leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>{writer}
</profiles>
"""
_FASTDDS_WRITER = """
  <data_writer profile_name="flexsat_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>{heartbeat_ns}</nanosec></heartbeatPeriod>
    </times>
  </data_writer>"""


def use_fastdds_profile(announce_period: float = ANNOUNCE_PERIOD,
                        heartbeat_period: float | None = None) -> str | None:
    """Tune this process's Fast DDS participant; call before rclpy.init.

    Fast DDS re-announces a participant every 3 s; a participant started alongside others often
    misses their initial announcements and then learns of them only at its next announcement
    (measured: the lockstep plant waited 2.3-3.1 s for this recorder; with 0.2 s, 0.1-0.35 s).
    ``heartbeat_period`` (optional) makes reliable writers heartbeat that often, so waiting for
    acknowledgements takes milliseconds instead of up to 3 s. Only for rmw_fastrtps and only
    when the user has no profile file of their own. Returns the profile path (or None).
    """
    rmw = os.environ.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    if not rmw.startswith('rmw_fastrtps') or any(
            os.environ.get(k) for k in ('FASTRTPS_DEFAULT_PROFILES_FILE',
                                        'FASTDDS_DEFAULT_PROFILES_FILE')):
        return None
    import hashlib
    import tempfile
    writer = '' if heartbeat_period is None else _FASTDDS_WRITER.format(
        heartbeat_ns=int(heartbeat_period * 1e9))
    text = _FASTDDS_PROFILE.format(announce_ns=int(announce_period * 1e9), writer=writer)
    # One file per distinct profile, shared and kept (a killed process leaves nothing behind).
    path = os.path.join(tempfile.gettempdir(), 'flexsat_fastdds_'
                        + hashlib.sha256(text.encode()).hexdigest()[:16] + '.xml')
    try:
        with open(path, encoding='utf-8') as f:
            current = f.read()
    except OSError:
        current = None
    if current != text:
        tmp = f'{path}.{os.getpid()}.tmp'
        try:
            with open(tmp, 'w', encoding='utf-8') as f:
                f.write(text)
            os.replace(tmp, path)
        except OSError:
            return None
    os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = path
    return path


class StartupError(Exception):
    """Bad configuration or an unusable bag directory: one line, exit status 2."""


def message_class(type_name: str):
    """The Python class of 'pkg/msg/Type' (or 'pkg/Type'); StartupError if not installed."""
    parts = type_name.split('/')
    if len(parts) == 2:
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3 or parts[1] != 'msg' or not all(parts):
        raise StartupError(f'not a message type name: {type_name!r} (want pkg/msg/Type)')
    try:
        return getattr(importlib.import_module(f'{parts[0]}.msg'), parts[2])
    except (ImportError, AttributeError):
        raise StartupError(f'message type {type_name} is not installed') from None


def type_name_of(cls) -> str:
    return f'{cls.__module__.split(".")[0]}/msg/{cls.__name__}'


def leading_stamp_ns(data: bytes) -> int | None:
    """The builtin_interfaces/Time a CDR message starts with, in ns; None if it cannot be one."""
    if len(data) < 12:
        return None
    sec, nsec = struct.unpack_from('<iI' if data[1] & 1 else '>iI', data, 4)
    if sec < 0 or nsec >= 1_000_000_000:
        return None
    return sec * 1_000_000_000 + nsec


def _descriptor(name, ptype, description, *, int_range=None, float_range=None):
    d = ParameterDescriptor(name=name, type=ptype, description=description, read_only=True)
    if int_range:
        d.integer_range = [IntegerRange(from_value=int_range[0], to_value=int_range[1], step=1)]
    if float_range:
        d.floating_point_range = [FloatingPointRange(from_value=float(float_range[0]),
                                                     to_value=float(float_range[1]), step=0.0)]
    return d


_T = ParameterType
#: The recorder's parameters: name -> (default, descriptor). All read-only (fixed at start).
PARAMETERS = {
    'bag': ('', _descriptor('bag', _T.PARAMETER_STRING,
                            'bag directory to create (must not exist); empty: '
                            'flexsat_<date>-<time> in the working directory')),
    'topics': ([''], _descriptor('topics', _T.PARAMETER_STRING_ARRAY,
                                 'topics to record, "name" or "name:pkg/msg/Type"; empty: every '
                                 'flexsat topic, /clock, /diagnostics, /parameter_events, /rosout')),
    'compression': ('zstd', _descriptor('compression', _T.PARAMETER_STRING,
                                        'MCAP chunk compression: zstd, lz4 or none')),
    'chunk_size': (bagmod.DEFAULT_CHUNK_SIZE, _descriptor(
        'chunk_size', _T.PARAMETER_INTEGER, 'uncompressed bytes of messages per chunk [B]',
        int_range=(1024, 1 << 30))),
    'max_bag_size': (0, _descriptor('max_bag_size', _T.PARAMETER_INTEGER,
                                    'split: start a new file before this size [B]; 0: no limit',
                                    int_range=(0, 1 << 62))),
    'max_bag_duration': (0.0, _descriptor('max_bag_duration', _T.PARAMETER_DOUBLE,
                                          'split: start a new file after this span of log time '
                                          '[s]; 0: no limit', float_range=(0.0, 1e9))),
    'flush_period': (1.0, _descriptor('flush_period', _T.PARAMETER_DOUBLE,
                                      'write the open chunk at least this often [s] (what a '
                                      'SIGKILL can lose)', float_range=(0.01, 3600.0))),
    'qos_depth': (10000, _descriptor('qos_depth', _T.PARAMETER_INTEGER,
                                     'history depth of each subscription [messages]',
                                     int_range=(1, 1_000_000))),
    'start_gate': (True, _descriptor('start_gate', _T.PARAMETER_BOOL,
                                     'subscribe to the measurement only once every other '
                                     'recorded loop topic has a matched publisher (so the '
                                     'lockstep plant cannot start before the recorder hears '
                                     'the whole loop)')),
    'start_gate_timeout': (30.0, _descriptor('start_gate_timeout', _T.PARAMETER_DOUBLE,
                                             'open the start gate anyway after this long [s]',
                                             float_range=(0.0, 3600.0))),
    'run_params_file': ('', _descriptor('run_params_file', _T.PARAMETER_STRING,
                                        "ROS params YAML of the run's resolved parameters, "
                                        'embedded in the bag metadata (custom_data)')),
    'run_case': ('', _descriptor('run_case', _T.PARAMETER_STRING,
                                 'case name (A1, ...) embedded in the bag metadata')),
}


def _params_from_options(opts) -> list[Parameter]:
    """Command-line options as parameter overrides (they win over --ros-args -p)."""
    out = []
    for opt, name, kind in (('bag', 'bag', str), ('compression', 'compression', str),
                            ('chunk_size', 'chunk_size', int), ('max_bag_size', 'max_bag_size', int),
                            ('max_bag_duration', 'max_bag_duration', float),
                            ('flush_period', 'flush_period', float),
                            ('run_params', 'run_params_file', str), ('case', 'run_case', str)):
        value = getattr(opts, opt)
        if value is not None:
            out.append(Parameter(name, value=kind(value)))
    if opts.topics:
        out.append(Parameter('topics', value=list(opts.topics)))
    return out


class RecorderNode(Node):
    def __init__(self, *, parameter_overrides=(), **kwargs):
        super().__init__('recorder', parameter_overrides=list(parameter_overrides), **kwargs)
        v = {}
        for name, (default, desc) in PARAMETERS.items():
            try:
                v[name] = self.declare_parameter(name, default, desc).value
            except Exception as exc:  # type mismatch or out of range in an override
                raise StartupError(f'parameter {name}: {exc}') from None
        self.values = v
        if v['compression'] not in ('zstd', 'lz4', 'none'):
            raise StartupError(f"compression: {v['compression']!r} is not one of zstd, lz4, none")
        self.bag_dir = v['bag'] or datetime.datetime.now().strftime('flexsat_%Y%m%d-%H%M%S')
        custom = {RECORDER_KEY: f'flexsat_ros recorder, started '
                                f'{datetime.datetime.now().astimezone().isoformat(timespec="seconds")}'}
        if v['run_params_file']:
            try:
                with open(v['run_params_file'], encoding='utf-8') as f:
                    custom[RUN_PARAMS_KEY] = f.read()
            except OSError as exc:
                raise StartupError(f'run_params_file {v["run_params_file"]}: {exc.strerror}') from None
        if v['run_case']:
            custom[RUN_CASE_KEY] = v['run_case']
        wanted = self._wanted_topics([t for t in v['topics'] if t])

        self.qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=v['qos_depth'],
                              reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.VOLATILE)
        self.counts: dict[str, int] = {}
        self.types: dict[str, str] = {}
        self._in_bag: set[str] = set()
        self._pending_types: dict[str, None] = {}   # names waiting for a publisher to tell the type
        self.received = 0
        self.closed = False
        self.subs: dict[str, object] = {}
        self.lost: dict[str, int] = {}
        try:
            self.writer = bagmod.BagWriter(
                self.bag_dir, custom_data=custom, compression=v['compression'],
                chunk_size=v['chunk_size'], max_bag_size=v['max_bag_size'],
                max_bag_duration=v['max_bag_duration'])
        except bagmod.BagError as exc:
            raise StartupError(str(exc)) from None
        self._gate_topic = self.resolve_topic_name(m.MEASUREMENT.name)
        gated = v['start_gate'] and self._gate_topic in wanted and wanted[self._gate_topic]
        self._gate: list[str] | None = None
        if gated:
            resolved = [self.resolve_topic_name(t) for t in GATE_TOPICS]
            self._gate = [t for t in resolved if t in wanted and wanted[t]]
            self._gate_deadline = time.monotonic() + v['start_gate_timeout']
            self._gate_since: float | None = None
        for name, type_name in wanted.items():
            if type_name is None:
                self._pending_types[name] = None
            elif gated and name == self._gate_topic:
                self.types[name] = type_name_of(message_class(type_name))  # subscribed later
                self.counts[name] = 0
            else:
                self._subscribe(name, type_name)
        if gated:
            self.check_gate()
        if self._pending_types:
            self._type_timer = self.create_timer(0.1, self._discover_types)

    def _wanted_topics(self, requested: list[str]) -> dict[str, str | None]:
        """Resolved topic name -> type name (None: to be discovered)."""
        known = {self.resolve_topic_name(k): t for k, t in DEFAULT_TOPICS.items()}
        if not requested:
            return known
        out: dict[str, str | None] = {}
        for item in requested:
            name, _, type_name = item.partition(':')
            try:
                resolved = self.resolve_topic_name(name)
            except Exception:
                raise StartupError(f'not a valid topic name: {name!r}') from None
            if type_name:
                message_class(type_name)  # fail now if not installed
            out[resolved] = type_name or known.get(resolved)
        return out

    # --- subscriptions ---------------------------------------------------------------------------
    def _subscribe(self, name: str, type_name: str) -> None:
        cls = message_class(type_name)
        self.types[name] = type_name_of(cls)
        self.counts[name] = 0
        qos = self.qos
        if name == '/rosout':   # its publishers keep recent logs for late joiners: take them
            qos = QoSProfile(history=qos.history, depth=qos.depth, reliability=qos.reliability,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.subs[name] = self.create_subscription(
            cls, name, self._callback(name, cls), qos, raw=True,
            event_callbacks=SubscriptionEventCallbacks(message_lost=self._lost_callback(name)))

    def _lost_callback(self, topic: str):
        """The middleware says samples never reached us (e.g. overwritten in a publisher's
        history before they could be repaired): count, warn once per topic, note in the bag."""
        def on_lost(info):
            first = topic not in self.lost
            total = int(getattr(info, 'total_count', 0) or 0)
            self.lost[topic] = max(total, self.lost.get(topic, 0)
                                   + int(getattr(info, 'total_count_change', 0) or 0))
            if first:
                self.get_logger().warning(f'{topic}: the middleware reports message(s) lost '
                                          '(counted in the summary and the bag metadata)')
            if hasattr(self.writer, 'set_custom_data'):
                self.writer.set_custom_data(LOST_KEY, yaml.safe_dump(self.lost, sort_keys=True))
        return on_lost

    def check_gate(self) -> None:
        """Subscribe to the measurement once the other loop topics have matched publishers."""
        if self._gate is None:
            return
        now = time.monotonic()
        missing = [t for t in self._gate if self.subs[t].get_publisher_count() < 1]
        if missing:
            self._gate_since = None
            if now < self._gate_deadline:
                return
            self.get_logger().warning(
                f'start gate timed out: no publisher matched on {", ".join(missing)}; '
                f'recording {self._gate_topic} anyway (those topics may miss messages)')
        else:
            if self._gate_since is None:
                self._gate_since = now
            if now - self._gate_since < GATE_SETTLE:
                return
        self._gate = None
        self._subscribe(self._gate_topic, self.types[self._gate_topic])
        self.get_logger().info(f'loop publishers matched: recording {self._gate_topic}')

    def _callback(self, topic: str, cls):
        """The subscription callback: record the message, then take and record every further
        message already waiting on this subscription (one executor pass per burst instead of one
        per message: ~2.5 us instead of ~85 us of executor overhead per message, measured)."""
        writer, counts = self.writer, self.counts

        def record(data, info):
            recv = info.get('received_timestamp') or time.time_ns()
            if topic not in self._in_bag:
                self._add_to_bag(topic)
            pub = leading_stamp_ns(data)
            writer.write(topic, data, recv, recv if pub is None else pub)
            counts[topic] += 1
            self.received += 1

        def on_message(data, info):
            record(data, info)
            handle = self.subs[topic].handle
            for _ in range(DRAIN_BATCH):
                with handle:
                    taken = handle.take_message(cls, True)
                if taken is None:
                    break
                record(*taken)
        return on_message

    def _offered_qos(self, topic: str) -> str:
        try:
            infos = self.get_publishers_info_by_topic(topic)
        except Exception:
            infos = []
        return bagmod.qos_profiles_yaml(*(i.qos_profile for i in infos)) if infos else ''

    def _add_to_bag(self, topic: str) -> None:
        self.writer.add_topic(topic, self.types[topic], self._offered_qos(topic))
        self._in_bag.add(topic)

    def _discover_types(self) -> None:
        graph = dict(self.get_topic_names_and_types())
        for name in list(self._pending_types):
            types = graph.get(name)
            if not types:
                continue
            del self._pending_types[name]
            if len(types) > 1:
                self.get_logger().warning(f'{name} has several types {types}: recording {types[0]}')
            try:
                self._subscribe(name, types[0])
            except StartupError as exc:
                self.get_logger().error(f'{name}: {exc}; not recorded')
                continue
            self.get_logger().info(f'recording {name} ({types[0]})')
        if not self._pending_types:
            self._type_timer.cancel()

    # --- end -------------------------------------------------------------------------------------
    def finalize(self) -> None:
        """Add the topics that got no message (so the bag lists every recorded topic), close."""
        for topic in self.types:
            if topic not in self._in_bag:
                self._add_to_bag(topic)
        self.writer.close()
        self.closed = True

    def summary(self) -> str:
        complete = 'complete' if self.closed else 'incomplete'
        lines = [f'recorded {self.received} messages to {self.bag_dir} ({complete}, '
                 f'{len(self.writer.files)} file(s))']
        width = max((len(t) for t in self.counts), default=0)
        for topic in sorted(self.counts):
            lost = f'  ({self.lost[topic]} lost)' if topic in self.lost else ''
            lines.append(f'  {topic:<{width}}  {self.counts[topic]}{lost}')
        for topic in self._pending_types:
            lines.append(f'  {topic:<{width}}  (never published: not recorded)')
        return '\n'.join(lines)


def build_parser(prog: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description='Record flexsat topics to a rosbag2 MCAP '
                                 'bag (options override --ros-args -p parameters).')
    ap.add_argument('--bag', '-o', help='bag directory to create (must not exist)')
    ap.add_argument('--topics', nargs='+', metavar='TOPIC',
                    help='topics to record ("name" or "name:pkg/msg/Type"); default: the run\'s')
    ap.add_argument('--compression', choices=('zstd', 'lz4', 'none'))
    ap.add_argument('--chunk-size', type=int, metavar='BYTES')
    ap.add_argument('--max-bag-size', type=int, metavar='BYTES', help='split files by size')
    ap.add_argument('--max-bag-duration', type=float, metavar='S', help='split files by duration')
    ap.add_argument('--flush-period', type=float, metavar='S')
    ap.add_argument('--run-params', metavar='FILE', help='params YAML of the run, embedded in the bag')
    ap.add_argument('--case', help='case name (A1, ...) embedded in the bag')
    return ap


def main(args=None):
    args, prog, opts = command_line(args, 'recorder', build_parser)

    stop = {'signals': 0}

    def on_signal(signum, frame):
        stop['signals'] += 1
        if stop['signals'] > 1:        # a second signal: stop draining, finalize now
            raise KeyboardInterrupt
    use_fastdds_profile()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    node = executor = None
    status = 0
    try:
        # Not the EventsExecutor of the loop nodes: it gives raw messages without message info,
        # so no reception time; the callbacks drain their subscription, which costs less anyway.
        executor = rclpy.executors.SingleThreadedExecutor()
        node = RecorderNode(parameter_overrides=_params_from_options(opts))
        executor.add_node(node)
        print(f'recording {len(node.types) + len(node._pending_types)} topics to {node.bag_dir}',
              flush=True)
        period = node.values['flush_period']
        next_flush = time.monotonic() + period
        while not stop['signals'] and rclpy.ok():
            before = node.received
            executor.spin_once(timeout_sec=min(0.1 if node._gate is None else 0.02, period))
            node.check_gate()
            if node.received != before:
                # Busy: let messages gather (their times are the middleware's), so that one
                # executor pass takes many; the subscriptions' depth holds far more than this.
                time.sleep(BATCH_PAUSE)
            now = time.monotonic()
            if now >= next_flush:
                node.writer.flush()
                next_flush = now + period
        # Drain what the middleware already holds, then finalize.
        deadline = time.monotonic() + DRAIN_MAX
        last, idle_since = node.received, time.monotonic()
        while rclpy.ok() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.02)
            now = time.monotonic()
            if node.received != last:
                last, idle_since = node.received, now
            elif now - idle_since >= DRAIN_IDLE:
                break
    except KeyboardInterrupt:
        pass
    except StartupError as exc:
        print(f'{prog}: error: {exc}', file=sys.stderr, flush=True)
        status = 2
    except bagmod.BagError as exc:
        print(f'{prog}: error: {exc}', file=sys.stderr, flush=True)
        status = 2
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        if node is not None:
            try:
                node.finalize()
            except bagmod.BagError as exc:
                if status == 0:
                    print(f'{prog}: error: {exc}', file=sys.stderr, flush=True)
                status = 2
            print(node.summary(), flush=True)
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return status


if __name__ == '__main__':
    raise SystemExit(main())
