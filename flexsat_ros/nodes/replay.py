"""The replay node: publishes a bag's messages again, with their recorded types and QoS.

    flexsat replay BAG [--topics T ...] [--remap FROM=TO ...] [--rate X | --fast] [--clock]
                       [--loop] [--start-offset S] [--wait-for-subscribers N] [--delay S]
    ros2 run flexsat_ros replay BAG ...      (or --ros-args -p bag:=BAG -p rate:=2.0 ...)

Timing: by default each message goes out at its recorded log (receive) time, relative to the first
one replayed, divided by ``rate``. With ``fast`` the messages go out back to back in recorded
order, as fast as the subscribers acknowledge them: each reliable writer keeps ``FAST_DEPTH``
messages for repair and, every ``FAST_WINDOW`` messages, waits until every subscriber has
acknowledged them. DDS acknowledges receipt, not processing: a subscriber whose own history is
shorter than its backlog can still drop (to drive a lockstep controller, `flexsat regress` waits
for each answer). Under Fast DDS (and no profile file of the user's) this process's writers
heartbeat every 10 ms, so acknowledgements arrive in milliseconds, and the participant announces
itself every 0.2 s (see recorder.use_fastdds_profile).

``clock``: publish /clock from the recorded stamps (the messages' publish times, which the
recorder takes from their header stamps) instead of replaying the recorded /clock: one tick
before each sim-time message whose stamp is later than the last tick.

QoS per topic from the bag's metadata.yaml (the publishers' offered profiles): reliable unless a
publisher was best effort, transient local only if all were, finite deadline/lifespan kept,
history keep last with depth max(recorded, 100). ``topics`` selects (default: every topic in the
bag), ``remap`` renames on output, ``start_offset`` skips the first seconds of the bag, ``loop``
repeats until interrupted. A bag the recorder could not finish is replayed up to its last complete
chunk, with a warning. A missing or corrupt bag, an unknown topic or an uninstalled type: one line
on stderr, exit status 2.
"""
from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path

import rclpy
import yaml
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile,
                       ReliabilityPolicy)
from rclpy.signals import SignalHandlerOptions

from .. import bag as bagmod
from .. import interface as m
from .spin import command_line
from .recorder import StartupError, message_class, use_fastdds_profile

#: Topics whose stamps are wall time, never sim time (not used for a generated /clock).
WALL_STAMPED = ('/rosout', '/parameter_events', m.DIAGNOSTICS.name)
MIN_DEPTH = 100      # writer history at least: DDS can repair a sample while it is kept
FAST_DEPTH = 1000    # fast mode: writer history, so DDS can repair anything in flight
FAST_WINDOW = 500    # fast mode: messages per topic between waits for every acknowledgement
ACK_TIMEOUT = 5.0    # s for subscribers to acknowledge a window (and at the end)
HEARTBEAT_PERIOD = 0.01   # s: Fast DDS writer heartbeat period we ask for (default 3 s)

_INFINITE_S = 9223372036


def _descriptor(name, ptype, description, *, float_range=None, int_range=None):
    d = ParameterDescriptor(name=name, type=ptype, description=description, read_only=True)
    if float_range:
        d.floating_point_range = [FloatingPointRange(from_value=float(float_range[0]),
                                                     to_value=float(float_range[1]), step=0.0)]
    if int_range:
        d.integer_range = [IntegerRange(from_value=int_range[0], to_value=int_range[1], step=1)]
    return d


_T = ParameterType
#: The replay node's parameters: name -> (default, descriptor). All read-only (fixed at start).
PARAMETERS = {
    'bag': ('', _descriptor('bag', _T.PARAMETER_STRING, 'bag directory to replay')),
    'topics': ([''], _descriptor('topics', _T.PARAMETER_STRING_ARRAY,
                                 'topics to replay (bag names); empty: all')),
    'remap': ([''], _descriptor('remap', _T.PARAMETER_STRING_ARRAY,
                                'output renames, each "from=to" (bag name to published name)')),
    'rate': (1.0, _descriptor('rate', _T.PARAMETER_DOUBLE,
                              'playback speed factor on the recorded timing [-]',
                              float_range=(1e-3, 1e6))),
    'fast': (False, _descriptor('fast', _T.PARAMETER_BOOL,
                                'ignore recorded timing: publish as fast as subscribers '
                                'acknowledge')),
    'clock': (False, _descriptor('clock', _T.PARAMETER_BOOL,
                                 'publish /clock from the recorded stamps instead of replaying '
                                 'the recorded /clock')),
    'loop': (False, _descriptor('loop', _T.PARAMETER_BOOL, 'repeat until interrupted')),
    'start_offset': (0.0, _descriptor('start_offset', _T.PARAMETER_DOUBLE,
                                      'skip this much of the bag from its start [s]',
                                      float_range=(0.0, 1e9))),
    'wait_for_subscribers': (0, _descriptor('wait_for_subscribers', _T.PARAMETER_INTEGER,
                                            'before starting, wait until every replayed topic has '
                                            'this many subscribers', int_range=(0, 1000))),
    'wait_timeout': (10.0, _descriptor('wait_timeout', _T.PARAMETER_DOUBLE,
                                       'longest wait for subscribers [s] (then start anyway)',
                                       float_range=(0.0, 3600.0))),
    'delay': (0.5, _descriptor('delay', _T.PARAMETER_DOUBLE,
                               'pause before the first message, after waiting for subscribers: '
                               'their side of the match may complete later than ours [s]',
                               float_range=(0.0, 3600.0))),
}


def _policy(enum, name: str, default):
    try:
        return enum[str(name).upper()]
    except KeyError:
        return default


def _duration(d) -> Duration | None:
    if not isinstance(d, dict):
        return None
    sec, nsec = int(d.get('sec', 0)), int(d.get('nsec', 0))
    if sec >= _INFINITE_S or (sec == 0 and nsec == 0):
        return None
    return Duration(seconds=sec, nanoseconds=nsec)


def qos_from_offered(profiles: list) -> QoSProfile:
    """One QoS a replay publisher offers, from the recorded offered profiles (rosbag2 v9 form)."""
    profiles = [p for p in (profiles or []) if isinstance(p, dict)]
    rel = [_policy(ReliabilityPolicy, p.get('reliability'), ReliabilityPolicy.RELIABLE)
           for p in profiles]
    dur = [_policy(DurabilityPolicy, p.get('durability'), DurabilityPolicy.VOLATILE)
           for p in profiles]
    depth = max([int(p.get('depth') or 0) for p in profiles] + [MIN_DEPTH])
    qos = QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=(ReliabilityPolicy.BEST_EFFORT if ReliabilityPolicy.BEST_EFFORT in rel
                     else ReliabilityPolicy.RELIABLE),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL
                    if dur and all(d == DurabilityPolicy.TRANSIENT_LOCAL for d in dur)
                    else DurabilityPolicy.VOLATILE))
    if len(profiles) >= 1:
        p = profiles[0]
        for key in ('deadline', 'lifespan'):
            d = _duration(p.get(key))
            if d is not None and all(_duration(q.get(key)) == d for q in profiles):
                setattr(qos, key, d)
        if all(str(q.get('liveliness', '')).lower() == 'manual_by_topic' for q in profiles):
            qos.liveliness = LivelinessPolicy.MANUAL_BY_TOPIC
        lease = _duration(p.get('liveliness_lease_duration'))
        if lease is not None:
            qos.liveliness_lease_duration = lease
    return qos


def recorded_qos(bag_dir) -> dict[str, list]:
    """topic -> offered QoS profiles, from metadata.yaml ({} where it says nothing)."""
    try:
        doc = yaml.safe_load((Path(bag_dir) / 'metadata.yaml').read_text(encoding='utf-8'))
        entries = doc['rosbag2_bagfile_information']['topics_with_message_count']
    except (OSError, yaml.YAMLError, KeyError, TypeError):
        return {}
    out = {}
    for e in entries or []:
        try:
            meta = e['topic_metadata']
            q = meta.get('offered_qos_profiles') or []
            if isinstance(q, str):   # older metadata versions: YAML text
                q = yaml.safe_load(q) or []
            out[meta['name']] = q if isinstance(q, list) else []
        except (KeyError, TypeError, yaml.YAMLError):
            continue
    return out


def parse_remaps(items) -> dict[str, str]:
    """'from=to' or 'from:=to' items (topic names never hold '=') as {from: to}."""
    out = {}
    for item in items:
        src, sep, dst = item.partition('=')
        src = src[:-1] if src.endswith(':') else src
        if not sep or not src or not dst:
            raise StartupError(f'remap {item!r}: expected from=to')
        out[src] = dst
    return out


class Playlist:
    """The messages to replay, loaded (and so checked) before anything is published."""

    def __init__(self, bag_dir: str, topics: list[str], start_offset: float):
        self.bag_dir = bag_dir
        with bagmod.BagReader(bag_dir) as reader:
            self.info = reader.info()
            unknown = [t for t in topics if t not in self.info.topics]
            if unknown:
                raise StartupError(f'unknown topic {", ".join(unknown)} in {bag_dir}; the bag has: '
                                   f'{", ".join(sorted(self.info.topics)) or "no topics"}')
            self.topics = {t: self.info.topics[t].type_name for t in (topics or self.info.topics)}
            self.messages = list(reader.messages(list(self.topics)))
        if not self.messages:
            raise StartupError(f'no messages to replay in {bag_dir}'
                               + ('' if self.info.complete else ' (bag incomplete)'))
        if start_offset > 0:   # from the start of the bag (all topics), as ros2 bag play
            first = min([msg.log_time_ns for msg in self.messages[:1]]
                        + ([self.info.start_ns] if self.info.message_count else []))
            cut = first + int(round(start_offset * 1e9))
            self.messages = [msg for msg in self.messages if msg.log_time_ns >= cut]
            if not self.messages:
                raise StartupError(f'start offset {start_offset:g} s is past the end of {bag_dir}')


class ReplayNode(Node):
    def __init__(self, *, parameter_overrides=(), **kwargs):
        super().__init__('replay', parameter_overrides=list(parameter_overrides), **kwargs)
        self.v = {}
        for name, (default, desc) in PARAMETERS.items():
            try:
                self.v[name] = self.declare_parameter(name, default, desc).value
            except Exception as exc:  # type mismatch or out of range in an override
                raise StartupError(f'parameter {name}: {exc}') from None
        self.pubs = {}
        self.pub_clock = None
        self.published = 0
        self.loops = 0
        self._clocks = 0

    def setup(self, playlist: Playlist) -> None:
        """One publisher per replayed topic, with the recorded type and QoS."""
        v = self.v
        self.playlist = playlist
        remaps = parse_remaps([r for r in v['remap'] if r])
        if unknown := [r for r in remaps if r not in playlist.topics]:
            raise StartupError(f'remap of unknown topic {", ".join(unknown)}; replayed topics: '
                               f'{", ".join(sorted(playlist.topics))}')
        qos = recorded_qos(playlist.bag_dir)
        self.clock_from_stamps = v['clock']
        self.reliable = {}
        for topic, type_name in playlist.topics.items():
            if self.clock_from_stamps and topic in (m.CLOCK.name, m.CLOCK.name.lstrip('/')):
                continue
            cls = message_class(type_name)
            profile = qos_from_offered(qos.get(topic, []))
            if v['fast']:
                profile.depth = max(profile.depth, FAST_DEPTH)
            pub = self.create_publisher(cls, remaps.get(topic, topic), profile)
            self.pubs[topic] = pub
            self.reliable[topic] = profile.reliability == ReliabilityPolicy.RELIABLE
        if self.clock_from_stamps:
            from rosgraph_msgs.msg import Clock
            self._clock_msg = Clock()
            profile = qos_from_offered(
                qos.get(m.CLOCK.name, [{'reliability': 'reliable', 'durability': 'volatile'}]))
            if v['fast']:
                profile.depth = max(profile.depth, FAST_DEPTH)
            self.pub_clock = self.create_publisher(Clock, m.CLOCK.name, profile)

    def all_publishers(self):
        return list(self.pubs.values()) + ([self.pub_clock] if self.pub_clock else [])

    def wait_for_subscribers(self) -> None:
        n, timeout = self.v['wait_for_subscribers'], self.v['wait_timeout']
        if n <= 0:
            return
        deadline = time.monotonic() + timeout
        while True:
            short = [p.topic_name for p in self.all_publishers() if p.get_subscription_count() < n]
            if not short:
                return
            if time.monotonic() > deadline:
                self.get_logger().warning(f'fewer than {n} subscriber(s) on {", ".join(short)} '
                                          f'after {timeout:g} s: starting anyway')
                return
            time.sleep(0.02)

    def play_once(self) -> None:
        msgs = self.playlist.messages
        fast, rate = self.v['fast'], self.v['rate']
        pubs, reliable = self.pubs, self.reliable
        wall_stamped = {t for t in pubs if t in WALL_STAMPED or '/' + t.lstrip('/') in WALL_STAMPED}
        last_clock = -1
        t0_bag = msgs[0].log_time_ns
        t0 = time.monotonic()
        ack = Duration(seconds=ACK_TIMEOUT)
        sent = dict.fromkeys(pubs, 0)
        for msg in msgs:
            pub = pubs.get(msg.topic)
            if pub is None:
                continue
            if not fast:
                delay = t0 + (msg.log_time_ns - t0_bag) * 1e-9 / rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            if (self.pub_clock is not None and msg.topic not in wall_stamped
                    and msg.publish_time_ns > last_clock):
                last_clock = msg.publish_time_ns
                m.set_stamp(self._clock_msg.clock, last_clock)
                self.pub_clock.publish(self._clock_msg)
                if fast:
                    self._clocks += 1
                    if self._clocks % FAST_WINDOW == 0:
                        self.pub_clock.wait_for_all_acked(ack)
            pub.publish(msg.data)
            self.published += 1
            if fast and reliable[msg.topic]:
                sent[msg.topic] += 1
                if sent[msg.topic] % FAST_WINDOW == 0:
                    pub.wait_for_all_acked(ack)
        self.loops += 1

    def finish(self) -> None:
        """Let the last messages reach the subscribers before the participant goes."""
        for pub in self.all_publishers():
            pub.wait_for_all_acked(Duration(seconds=ACK_TIMEOUT))


def build_parser(prog: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description='Replay a flexsat bag (options override '
                                 '--ros-args -p parameters).')
    ap.add_argument('bag', nargs='?', help='bag directory')
    ap.add_argument('--topics', nargs='+', metavar='TOPIC', help='topics to replay (default all)')
    ap.add_argument('--remap', action='append', default=[], metavar='FROM=TO',
                    help='publish bag topic FROM as TO (repeatable; "FROM:=TO" would be taken '
                         'by ROS as a remap rule)')
    ap.add_argument('--rate', type=float, help='speed factor on the recorded timing (default 1)')
    ap.add_argument('--fast', action='store_true', default=None,
                    help='as fast as subscribers acknowledge, ignoring the recorded timing')
    ap.add_argument('--clock', action='store_true', default=None,
                    help='publish /clock from the recorded stamps')
    ap.add_argument('--loop', action='store_true', default=None, help='repeat until interrupted')
    ap.add_argument('--start-offset', type=float, metavar='S', help='skip the first S seconds')
    ap.add_argument('--wait-for-subscribers', type=int, metavar='N',
                    help='wait until every topic has N subscribers before starting')
    ap.add_argument('--wait-timeout', type=float, metavar='S',
                    help='longest wait for subscribers (default 10 s)')
    ap.add_argument('--delay', type=float, metavar='S',
                    help='pause before the first message (default 0.5 s), after the wait for '
                         'subscribers')
    return ap


def _params_from_options(opts) -> list[Parameter]:
    out = []
    for opt, name, kind in (('bag', 'bag', str), ('rate', 'rate', float), ('fast', 'fast', bool),
                            ('clock', 'clock', bool), ('loop', 'loop', bool),
                            ('start_offset', 'start_offset', float),
                            ('wait_for_subscribers', 'wait_for_subscribers', int),
                            ('wait_timeout', 'wait_timeout', float),
                            ('delay', 'delay', float)):
        value = getattr(opts, opt)
        if value is not None:
            out.append(Parameter(name, value=kind(value)))
    if opts.topics:
        out.append(Parameter('topics', value=list(opts.topics)))
    if opts.remap:
        out.append(Parameter('remap', value=list(opts.remap)))
    return out


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def main(args=None):
    args, prog, opts = command_line(args, 'replay', build_parser)
    use_fastdds_profile(heartbeat_period=HEARTBEAT_PERIOD)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    node = None
    status = 0
    t_start = time.monotonic()
    try:
        node = ReplayNode(parameter_overrides=_params_from_options(opts))
        bag_dir = node.v['bag']
        if not bag_dir:
            raise StartupError('no bag given (flexsat replay BAG, or -p bag:=DIR)')
        playlist = Playlist(bag_dir, [t for t in node.v['topics'] if t], node.v['start_offset'])
        if not playlist.info.complete:
            print(f'{prog}: warning: {bag_dir} is incomplete (recorder did not finish); '
                  f'replaying the {len(playlist.messages)} messages up to its last complete chunk',
                  file=sys.stderr, flush=True)
        node.setup(playlist)
        mode = 'as fast as acknowledged' if node.v['fast'] else f'at rate {node.v["rate"]:g}'
        print(f'replaying {len(playlist.messages)} messages on {len(node.pubs)} topics from '
              f'{bag_dir} {mode}' + (' with /clock from the stamps' if node.v['clock'] else '')
              + (', looping' if node.v['loop'] else ''), flush=True)
        node.wait_for_subscribers()
        if node.v['delay'] > 0:   # a subscriber's side of the match may come later than ours
            time.sleep(node.v['delay'])
        t_start = time.monotonic()
        while True:
            node.play_once()
            if not node.v['loop']:
                break
        node.finish()
    except KeyboardInterrupt:
        pass
    except (StartupError, bagmod.BagError) as exc:
        print(f'{prog}: error: {exc}', file=sys.stderr, flush=True)
        status = 2
    finally:
        signal.signal(signal.SIGTERM, previous)
        if node is not None and node.published:
            print(f'replayed {node.published} messages ({node.loops} complete pass(es)) in '
                  f'{time.monotonic() - t_start:.3f} s', flush=True)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return status


if __name__ == '__main__':
    raise SystemExit(main())
