"""The recorder node: writes the run's topics, serialized as they arrive, to a rosbag2 MCAP bag.

    flexsat record --bag DIR [--topics T ...] [--run-params FILE] [--case A1] [...]
    python -m flexsat_ros.nodes.recorder --ros-args -p bag:=DIR -p run_params_file:=FILE

Parameters: the ``recorder`` rows of flexsat_ros.params.TABLE; the options override them. Subscriptions
are raw (CDR bytes, never decoded), reliable, with a deep history (``qos_depth``); the run start
(interface.RUN) and /rosout are transient local, so a late recorder still gets them. They exist before
anything else happens, and then one line ``recording N topics to DIR`` is printed (``flexsat sil`` waits
for it). Default topics: interface.RECORDED_TOPICS; ``topics`` lists others (``name`` or
``name:pkg/msg/Type``; an unknown type is taken from the graph once a publisher appears).

Per message: log time = receive time, publish time = send time (the middleware's reception and source
timestamps, as rosbag2 records them). A topic enters the bag with its first message, with the QoS its
publishers offer; topics that never got a message are added at the end.

Loss: every message carries its publisher's sequence number (``publication_sequence_number``: 1, 2, ...
per publisher). Per topic the recorder counts what the publishers published while it listened against
what it wrote; a gap is a lost message. The counts go to custom_data (interface.BAG_LOSS) with every
metadata write, the recorder's verdict (interface.BAG_RUN_STATUS: partial while recording, then complete
or partial with reasons) at the end. rmw gives no publisher id, so with several publishers on a topic
messages are assigned to publishers by sequence continuity.

Start gate (``start_gate``): the measurement subscription is created only once every other recorded
loop topic has a matched publisher, plus ``GATE_SETTLE``, or after ``start_gate_timeout`` with a warning:
the lockstep plant, which waits for ``min_subscribers`` measurement subscribers, cannot start before the
recorder hears the whole loop.

The open chunk is written every ``flush_period`` s, so SIGKILL loses at most that much. SIGINT/SIGTERM:
messages the middleware already holds are drained, the bag is finished, its path and per-topic counts
printed. Exit status 2 for bad configuration or a write error (bag exists, disk full), 1 for a bag that
lost messages, else 0. The executor is the SingleThreadedExecutor: the EventsExecutor gives raw messages
without message info. A message's callback drains every subscription and pauses (``BATCH_PAUSE``), so the
executor waits once per batch, not once per message.
"""
from __future__ import annotations

import argparse
import datetime
import functools
import sys
import time

import yaml
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from .. import bag as bagmod
from .. import interface as m
from . import parameters
from .loss import Loss
from .raw import StartupError, message_class, type_name_of
from .realtime import set_niceness
from .spin import command_line, run_node

#: Loop topics the start gate waits for (those of them that are recorded).
GATE_TOPICS = (m.REFERENCE.name, m.TORQUE.name, m.TRUTH.name, m.CONTROLLER_STATE.name, m.CLOCK.name)
#: s after the last gate topic matched before subscribing to the measurement: we see a writer before
#: its node has necessarily seen our reader; that node hears of us within our announcement period.
GATE_SETTLE = 0.5
LATCHED = (m.RUN.name, m.ROSOUT.name)   # publishers keep what they sent for late joiners: take it
DRAIN_BATCH = 1000   # messages taken from one subscription at a time before yielding
# s a callback pauses after draining every subscription, so the next executor pass finds many messages
# waiting: one SingleThreadedExecutor wait costs about 1 ms of Python here (its wait set holds every
# subscription's event handlers), so one wait per message was most of the recorder's CPU in realtime.
BATCH_PAUSE = 0.005
DRAIN_IDLE = 0.2     # s after a stop signal: messages received until then are recorded
DRAIN_MAX = 20.0     # s at most spent draining


class RecorderNode(Node):
    def __init__(self, *, parameter_overrides=()):
        super().__init__('recorder', parameter_overrides=list(parameter_overrides))
        v = self.values = parameters.declare(self, 'recorder')
        set_niceness(v['niceness'])
        self.bag_dir = v['bag'] or datetime.datetime.now().strftime('flexsat_%Y%m%d-%H%M%S')
        custom = {m.BAG_RECORDER: 'flexsat_ros recorder, started '
                                  f'{datetime.datetime.now().astimezone().isoformat(timespec="seconds")}',
                  m.BAG_RUN_STATUS: yaml.safe_dump({'complete': False, 'partial': True, 'reasons': [
                      'recording in progress (the recorder did not finish)']})}
        if v['run_params_file']:
            try:
                with open(v['run_params_file'], encoding='utf-8') as f:
                    custom[m.BAG_RUN_PARAMS] = f.read()
            except (OSError, UnicodeDecodeError) as exc:
                raise StartupError(f'run_params_file {v["run_params_file"]}: '
                                   f'{getattr(exc, "strerror", None) or exc}') from None
        if v['run_case']:
            custom[m.BAG_CASE] = v['run_case']
        wanted = self._wanted_topics(v['topics'].split())
        self.qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=v['qos_depth'],
                              reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
        self.types: dict[str, str] = {}
        self.loss: dict[str, Loss] = {}
        self._in_bag: set[str] = set()
        self._pending_types: dict[str, None] = {}   # names waiting for a publisher to tell the type
        self.received = 0
        self.closed = False
        self.failed: str | None = None
        self.exit_status = 0
        self.plant: dict = {}                        # the last plant status heard on /diagnostics
        self.subs: dict[str, object] = {}
        self._records: dict[str, tuple] = {}         # topic -> (message class, record function)
        try:
            self.writer = bagmod.BagWriter(
                self.bag_dir, custom_data=custom, compression=v['compression'], chunk_size=v['chunk_size'],
                max_bag_size=v['max_bag_size'], max_bag_duration=v['max_bag_duration'])
        except bagmod.BagError as exc:
            raise StartupError(str(exc)) from None
        self._open_gate(wanted)
        for name, type_name in wanted.items():
            if type_name is None:
                self._pending_types[name] = None
            elif name != self._gate_topic or self._gate is None:
                self._subscribe(name, type_name)
        if self._pending_types:
            self._type_timer = self.create_timer(0.1, self._discover_types)
        self.create_timer(v['flush_period'], self._flush)
        print(f'recording {len(self.types) + len(self._pending_types)} topics to {self.bag_dir}', flush=True)

    def _wanted_topics(self, requested: list[str]) -> dict[str, str | None]:
        """Resolved topic name -> type name (None: to be discovered)."""
        known = {self.resolve_topic_name(k): t for k, t in m.TOPIC_TYPES.items()}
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
    def _open_gate(self, wanted: dict) -> None:
        self._gate_topic = self.resolve_topic_name(m.MEASUREMENT.name)
        self._gate: list[str] | None = None
        if not (self.values['start_gate'] and wanted.get(self._gate_topic)):
            return
        resolved = [self.resolve_topic_name(t) for t in GATE_TOPICS]
        self._gate = [t for t in resolved if wanted.get(t)]
        self._gate_deadline = time.monotonic() + self.values['start_gate_timeout']
        self._gate_since: float | None = None
        self._gate_type = wanted[self._gate_topic]
        self.types[self._gate_topic] = type_name_of(message_class(self._gate_type))
        self._gate_timer = self.create_timer(0.02, self.check_gate)

    def _subscribe(self, name: str, type_name: str) -> None:
        cls = message_class(type_name)
        self.types[name] = type_name_of(cls)
        self.loss.setdefault(name, Loss())
        qos = self.qos
        if name in {self.resolve_topic_name(t) for t in LATCHED}:
            qos = QoSProfile(history=qos.history, depth=qos.depth, reliability=qos.reliability,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        record = self._recorder(name)
        self._records[name] = (cls, record)

        def on_message(data, info):
            record(data, info)
            self.drain()
        self.subs[name] = self.create_subscription(
            cls, name, on_message, qos, raw=True,
            event_callbacks=SubscriptionEventCallbacks(message_lost=self._lost_callback(name)))

    def _lost_callback(self, topic: str):
        def on_lost(info):
            loss = self.loss[topic]
            if not loss.middleware_lost:
                self.get_logger().warning(f'{topic}: the middleware reports message(s) lost '
                                          '(counted in the summary and the bag metadata)')
            loss.middleware_lost = max(int(getattr(info, 'total_count', 0) or 0), loss.middleware_lost
                                       + int(getattr(info, 'total_count_change', 0) or 0))
        return on_lost

    def check_gate(self) -> None:
        """Subscribe to the measurement once the other loop topics have matched publishers."""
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
        self._gate_timer.cancel()
        self._subscribe(self._gate_topic, self._gate_type)
        self.get_logger().info(f'loop publishers matched: recording {self._gate_topic}')

    def _recorder(self, topic: str):
        """The function that records one message of ``topic``. A subscription callback records its
        message, then every further one already waiting (one executor pass per burst: ~2.5 us instead
        of ~85 us of executor overhead per message)."""
        writer, loss = self.writer, self.loss[topic]
        diagnostics = topic == self.resolve_topic_name(m.DIAGNOSTICS.name)

        def record(data, info):
            if self.failed:
                return
            recv = info.get('received_timestamp') or time.time_ns()
            try:
                if topic not in self._in_bag:
                    self._add_to_bag(topic)
                writer.write(topic, data, recv, info.get('source_timestamp') or recv)
            except bagmod.BagError as exc:
                self._fail(exc)
                return
            loss.add(info.get('publication_sequence_number'), self.subs[topic].get_publisher_count())
            self.received += 1
            if diagnostics:
                self._on_diagnostics(data)
        return record

    def drain(self) -> None:
        """Record what waits on every subscription, then pause BATCH_PAUSE."""
        for topic, (cls, record) in list(self._records.items()):
            self.take(topic, cls, record)
        time.sleep(BATCH_PAUSE)

    def take(self, topic: str, cls, record, until_ns: int | None = None) -> int:
        """Record what waits on the subscription (at most DRAIN_BATCH; with ``until_ns``, up to the first
        message received after it); how many there were."""
        handle = self.subs[topic].handle
        for n in range(DRAIN_BATCH):
            with handle:
                taken = handle.take_message(cls, True)
            if taken is None:
                return n
            record(*taken)
            if until_ns is not None and (taken[1].get('received_timestamp') or 0) > until_ns:
                return -1 - n
        return DRAIN_BATCH

    def _on_diagnostics(self, data: bytes) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.serialization import deserialize_message
        try:
            msg = deserialize_message(data, DiagnosticArray)
        except Exception:   # not ours to judge: it is recorded as it came
            return
        for status in msg.status:
            if status.name == m.status_name('plant', self.get_namespace()):
                self.plant = m.status_values(status)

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
            if not (types := graph.get(name)):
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

    # --- bookkeeping and end ---------------------------------------------------------------------
    def loss_stats(self) -> dict:
        return {t: loss.stats() for t, loss in sorted(self.loss.items())}

    def _flush(self) -> None:
        if self.failed:
            return
        self.writer.set_custom_data(m.BAG_LOSS, yaml.safe_dump(self.loss_stats(), sort_keys=True))
        try:
            self.writer.flush()
        except bagmod.BagError as exc:
            self._fail(exc)

    def _fail(self, exc: Exception) -> None:
        """A write error: stop recording (run_node ends the loop), say so once."""
        if not self.failed:
            self.failed = str(exc)
            self.exit_status = 2
            print(f'recorder: error: {exc}', file=sys.stderr, flush=True)

    def verdict(self) -> dict:
        reasons = []
        if self.plant.get('done') is not True:
            reasons.append('stopped before the plant finished' if self.plant else 'no plant status heard')
        lossy = {t: s for t, s in self.loss_stats().items() if s['lost']}
        reasons += [f'{t}: {s["lost"]} message(s) lost' for t, s in lossy.items()]
        return {'complete': not reasons, 'partial': self.plant.get('done') is not True, 'reasons': reasons}

    def on_exit(self, interrupted: bool = False) -> None:
        """Drain what the middleware received until DRAIN_IDLE after the stop, finish the bag, print the
        summary. A run still flying keeps sending: what arrives later is not waited for."""
        cutoff = time.time_ns() + int(DRAIN_IDLE * 1e9)
        deadline = time.monotonic() + DRAIN_MAX
        open_topics = set(self._records)
        while open_topics and not self.failed and time.monotonic() < deadline:
            taken = 0
            for topic in list(open_topics):
                n = self.take(topic, *self._records[topic], until_ns=cutoff)
                if n < 0:
                    open_topics.discard(topic)
                taken += abs(n)
            if not taken:
                if time.time_ns() > cutoff:
                    break
                time.sleep(0.01)
        self.finalize()
        print(self.summary(), flush=True)

    def finalize(self) -> None:
        """Add the topics that got no message, the loss counts and the verdict; close the bag."""
        if self.failed:
            return
        try:
            for topic in self.types:
                if topic not in self._in_bag:
                    self._add_to_bag(topic)
            self.writer.set_custom_data(m.BAG_LOSS, yaml.safe_dump(self.loss_stats(), sort_keys=True))
            self.writer.set_custom_data(m.BAG_RUN_STATUS, yaml.safe_dump(self.verdict(), sort_keys=False))
            self.writer.close()
        except bagmod.BagError as exc:
            self._fail(exc)
            return
        self.closed = True
        if any(s['lost'] for s in self.loss_stats().values()):
            self.exit_status = 1

    def summary(self) -> str:
        v = self.verdict()
        state = 'finished' if self.closed else 'NOT finished'
        run = 'run complete' if v['complete'] else 'run partial: ' + '; '.join(v['reasons'])
        lines = [f'recorded {self.received} messages to {self.bag_dir} ({state}, '
                 f'{len(self.writer.files)} file(s); {run})']
        stats = self.loss_stats()
        width = max((len(t) for t in stats), default=0)
        for topic, s in stats.items():
            lost = f'  ({s["lost"]} lost of {s["published"]} published)' if s['lost'] else ''
            lines.append(f'  {topic:<{width}}  {s["recorded"]}{lost}')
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


def _overrides(opts) -> list[Parameter]:
    """Command-line options as parameter overrides (they win over --ros-args -p)."""
    out = [Parameter(name, value=getattr(opts, opt)) for opt, name in (
        ('bag', 'bag'), ('compression', 'compression'), ('chunk_size', 'chunk_size'),
        ('max_bag_size', 'max_bag_size'), ('max_bag_duration', 'max_bag_duration'),
        ('flush_period', 'flush_period'), ('run_params', 'run_params_file'), ('case', 'run_case'))
        if getattr(opts, opt) is not None]
    if opts.topics:
        out.append(Parameter('topics', value=' '.join(opts.topics)))
    return out


def main(args=None):
    args, prog, opts = command_line(args, 'recorder', build_parser)
    factory = functools.partial(RecorderNode, parameter_overrides=_overrides(opts))
    return run_node(prog, factory, args, until=lambda node: node.failed, executor='single')


if __name__ == '__main__':
    raise SystemExit(main())
