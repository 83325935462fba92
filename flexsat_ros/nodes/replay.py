"""The replay node: publishes a bag's messages again, with their recorded types and QoS.

    flexsat replay BAG [--topics T ...] [--remap FROM=TO ...] [--rate X | --sim-time | --fast] [--clock]
                       [--loop] [--start-offset S] [--wait-for-subscribers N] [--delay S]
    python -m flexsat_ros.nodes.replay --ros-args -p replay_bag:=BAG -p rate:=2.0 ...

Parameters: the ``replay`` rows of flexsat_ros.params.TABLE; the options override them.

Pacing (``pacing``): ``log`` (the default) sends each message at its recorded log (receive) time,
relative to the first one replayed, divided by ``rate``: the bag plays as it was recorded. ``sim``
(``--sim-time``) paces by sim time instead: /clock and the header stamps of the sim-stamped topics,
divided by ``rate``; a lockstep bag (recorded at about 15x real time) then plays at simulated speed.
``fast`` sends back to back in recorded order, as fast as the subscribers acknowledge: each reliable
writer keeps ``FAST_DEPTH`` messages for repair and, every ``FAST_WINDOW`` messages, waits until every
subscriber has acknowledged them (DDS acknowledges receipt, not processing). Under Fast DDS this
process's writers heartbeat every 10 ms and the participant announces itself every 0.2 s.

``clock``: publish /clock from the recorded header stamps instead of replaying the recorded /clock: one
tick before each sim-stamped message whose stamp is later than the last tick.

QoS per topic from the bag's metadata (the publishers' offered profiles): reliable unless a publisher
was best effort, transient local only if all were, finite deadline/lifespan kept, history keep last with
depth max(recorded, 100). ``replay_topics`` selects (default: every topic in the bag), ``remap`` renames
on output, ``start_offset`` skips the first seconds of the bag, ``loop`` repeats until interrupted. A bag
the recorder could not finish is replayed up to its last complete chunk, with a warning. A missing or
corrupt bag, an unknown topic or an uninstalled type: one line on stderr, exit status 2.

Playback runs in a thread of its own while the node spins (nodes/spin.run_node); SIGINT/SIGTERM stop it
between two messages.
"""
from __future__ import annotations

import argparse
import functools
import sys
import threading
import time

import yaml
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy

from .. import bag as bagmod
from .. import interface as m
from . import parameters
from .raw import StartupError, leading_stamp_ns, message_class
from .spin import command_line, run_node

#: Topics whose stamps are wall time, never sim time (not used for a generated /clock or sim pacing).
WALL_STAMPED = ('/rosout', '/parameter_events')
MIN_DEPTH = 100      # writer history at least: DDS can repair a sample while it is kept
FAST_DEPTH = 1000    # fast mode: writer history, so DDS can repair anything in flight
FAST_WINDOW = 500    # fast mode: messages per topic between waits for every acknowledgement
ACK_TIMEOUT = 5.0    # s for subscribers to acknowledge a window (and at the end)
HEARTBEAT_PERIOD = 0.01   # s: Fast DDS writer heartbeat period we ask for (default 3 s)

_INFINITE_S = 9223372036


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


def recorded_qos(meta: dict | None) -> dict[str, list]:
    """topic -> offered QoS profiles, from the bag's metadata ({} where it says nothing)."""
    out = {}
    entries = (meta or {}).get('topics_with_message_count')
    for e in entries if isinstance(entries, list) else []:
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
        try:
            with bagmod.BagReader(bag_dir) as reader:
                self.info = reader.info()
                self.qos = recorded_qos(reader.meta)
                unknown = [t for t in topics if t not in self.info.topics]
                if unknown:
                    raise StartupError(f'unknown topic {", ".join(unknown)} in {bag_dir}; the bag has: '
                                       f'{", ".join(sorted(self.info.topics)) or "no topics"}')
                self.topics = {t: self.info.topics[t].type_name for t in (topics or self.info.topics)}
                self.messages = list(reader.messages(list(self.topics)))
        except bagmod.BagError as exc:
            raise StartupError(str(exc)) from None
        if not self.messages:
            raise StartupError(f'no messages to replay in {bag_dir}'
                               + ('' if self.info.complete else ' (bag incomplete)'))
        if start_offset > 0:   # from the start of the bag (all topics), as ros2 bag play
            first = min(self.messages[0].log_time_ns, self.info.start_ns or self.messages[0].log_time_ns)
            cut = first + int(round(start_offset * 1e9))
            self.messages = [msg for msg in self.messages if msg.log_time_ns >= cut]
            if not self.messages:
                raise StartupError(f'start offset {start_offset:g} s is past the end of {bag_dir}')
        self.wall_stamped = {t for t in self.topics if '/' + t.lstrip('/') in WALL_STAMPED}

    def sim_stamp(self, msg) -> int | None:
        """The sim time a message carries (/clock, or its leading header stamp), None if wall-stamped."""
        if msg.topic in self.wall_stamped:
            return None
        return leading_stamp_ns(msg.data)

    def due_times(self, pacing: str, rate: float) -> list[float]:
        """Seconds after the start at which each message goes out (``fast``: all zero)."""
        if pacing == 'fast':
            return [0.0] * len(self.messages)
        if pacing == 'log':
            t0 = self.messages[0].log_time_ns
            return [(msg.log_time_ns - t0) * 1e-9 / rate for msg in self.messages]
        out, now, t0 = [], None, None
        for msg in self.messages:   # sim time never goes back: a late stamp goes out at once
            stamp = self.sim_stamp(msg)
            if stamp is not None:
                t0 = stamp if t0 is None else t0
                now = stamp if now is None else max(now, stamp)
            out.append(0.0 if now is None else (now - t0) * 1e-9 / rate)
        return out


class ReplayNode(Node):
    def __init__(self, *, parameter_overrides=()):
        super().__init__('replay', parameter_overrides=list(parameter_overrides))
        v = self.v = parameters.declare(self, 'replay')
        if not v['replay_bag']:
            raise StartupError('no bag given (flexsat replay BAG, or -p replay_bag:=DIR)')
        self.playlist = Playlist(v['replay_bag'], v['replay_topics'].split(), v['start_offset'])
        self.pubs, self.reliable = {}, {}
        self.pub_clock = None
        self.published = self.loops = self._clocks = 0
        self._setup()
        self.stopping = threading.Event()
        self.finished = False
        self.t_start = time.monotonic()
        p = self.playlist
        if not p.info.complete:
            print(f'replay: warning: {p.bag_dir} is incomplete (recorder did not finish); replaying the '
                  f'{len(p.messages)} messages up to its last complete chunk', file=sys.stderr, flush=True)
        mode = {'fast': 'as fast as acknowledged', 'log': f'at rate {v["rate"]:g}',
                'sim': f'at rate {v["rate"]:g} of sim time'}[v['pacing']]
        print(f'replaying {len(p.messages)} messages on {len(self.pubs)} topics from {p.bag_dir} {mode}'
              + (' with /clock from the stamps' if v['clock'] else '') + (', looping' if v['loop'] else ''),
              flush=True)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _setup(self) -> None:
        """One publisher per replayed topic, with the recorded type and QoS."""
        v, p = self.v, self.playlist
        remaps = parse_remaps(v['remap'].split())
        if unknown := [r for r in remaps if r not in p.topics]:
            raise StartupError(f'remap of unknown topic {", ".join(unknown)}; replayed topics: '
                               f'{", ".join(sorted(p.topics))}')
        fast = v['pacing'] == 'fast'
        for topic, type_name in p.topics.items():
            if v['clock'] and '/' + topic.lstrip('/') == m.CLOCK.name:
                continue
            profile = qos_from_offered(p.qos.get(topic, []))
            profile.depth = max(profile.depth, FAST_DEPTH) if fast else profile.depth
            self.pubs[topic] = self.create_publisher(message_class(type_name), remaps.get(topic, topic),
                                                     profile)
            self.reliable[topic] = profile.reliability == ReliabilityPolicy.RELIABLE
        if v['clock']:
            from rosgraph_msgs.msg import Clock
            self._clock_msg = Clock()
            profile = qos_from_offered(p.qos.get(m.CLOCK.name, []))
            profile.depth = max(profile.depth, FAST_DEPTH) if fast else profile.depth
            self.pub_clock = self.create_publisher(Clock, m.CLOCK.name, profile)

    def all_publishers(self):
        return list(self.pubs.values()) + ([self.pub_clock] if self.pub_clock else [])

    def _run(self) -> None:
        try:
            self._wait_for_subscribers()
            if self.stopping.wait(self.v['delay']):   # a subscriber's side of the match may come later
                return
            self.t_start = time.monotonic()
            while not self.stopping.is_set():
                self.play_once()
                if not self.v['loop']:
                    break
        finally:
            self.finished = True

    def _wait_for_subscribers(self) -> None:
        n, timeout = self.v['wait_for_subscribers'], self.v['wait_timeout']
        deadline = time.monotonic() + timeout
        while n > 0 and not self.stopping.is_set():
            short = [p.topic_name for p in self.all_publishers() if p.get_subscription_count() < n]
            if not short:
                return
            if time.monotonic() > deadline:
                self.get_logger().warning(f'fewer than {n} subscriber(s) on {", ".join(short)} '
                                          f'after {timeout:g} s: starting anyway')
                return
            self.stopping.wait(0.02)

    def play_once(self) -> None:
        p, fast = self.playlist, self.v['pacing'] == 'fast'
        last_clock = -1
        t0 = time.monotonic()
        ack = Duration(seconds=ACK_TIMEOUT)
        sent = dict.fromkeys(self.pubs, 0)
        for msg, due in zip(p.messages, p.due_times(self.v['pacing'], self.v['rate'])):
            pub = self.pubs.get(msg.topic)
            if pub is None:
                continue
            if (delay := t0 + due - time.monotonic()) > 0 and self.stopping.wait(delay):
                return
            if self.stopping.is_set():
                return
            stamp = p.sim_stamp(msg) if self.pub_clock is not None else None
            if stamp is not None and stamp > last_clock:
                last_clock = stamp
                m.set_stamp(self._clock_msg.clock, stamp)
                self.pub_clock.publish(self._clock_msg)
                self._clocks += 1
                if fast and self._clocks % FAST_WINDOW == 0:
                    self.pub_clock.wait_for_all_acked(ack)
            pub.publish(msg.data)
            self.published += 1
            if fast and self.reliable[msg.topic]:
                sent[msg.topic] += 1
                if sent[msg.topic] % FAST_WINDOW == 0:
                    pub.wait_for_all_acked(ack)
        self.loops += 1

    def on_exit(self, interrupted: bool = False) -> None:
        """Stop the playback, let the last messages reach the subscribers, say what was sent."""
        self.stopping.set()
        self._thread.join()
        if not interrupted:
            for pub in self.all_publishers():
                pub.wait_for_all_acked(Duration(seconds=ACK_TIMEOUT))
        if self.published:
            print(f'replayed {self.published} messages ({self.loops} complete pass(es)) in '
                  f'{time.monotonic() - self.t_start:.3f} s', flush=True)


def build_parser(prog: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description='Replay a flexsat bag (options override '
                                 '--ros-args -p parameters).')
    ap.add_argument('bag', nargs='?', help='bag directory')
    ap.add_argument('--topics', nargs='+', metavar='TOPIC', help='topics to replay (default all)')
    ap.add_argument('--remap', action='append', default=[], metavar='FROM=TO',
                    help='publish bag topic FROM as TO (repeatable; "FROM:=TO" would be taken '
                         'by ROS as a remap rule)')
    ap.add_argument('--rate', type=float, help='speed factor on the recorded timing (default 1)')
    pacing = ap.add_mutually_exclusive_group()
    pacing.add_argument('--sim-time', dest='pacing', action='store_const', const='sim',
                        help='pace by sim time (/clock, header stamps) instead of the recorded log times')
    pacing.add_argument('--fast', dest='pacing', action='store_const', const='fast',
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
                    help='pause before the first message (default 0.5 s), after the wait for subscribers')
    return ap


def _overrides(opts) -> list[Parameter]:
    out = [Parameter(name, value=getattr(opts, opt)) for opt, name in (
        ('bag', 'replay_bag'), ('rate', 'rate'), ('pacing', 'pacing'), ('clock', 'clock'), ('loop', 'loop'),
        ('start_offset', 'start_offset'), ('wait_for_subscribers', 'wait_for_subscribers'),
        ('wait_timeout', 'wait_timeout'), ('delay', 'delay')) if getattr(opts, opt) is not None]
    if opts.topics:
        out.append(Parameter('replay_topics', value=' '.join(opts.topics)))
    if opts.remap:
        out.append(Parameter('remap', value=' '.join(opts.remap)))
    return out


def main(args=None):
    args, prog, opts = command_line(args, 'replay', build_parser)
    factory = functools.partial(ReplayNode, parameter_overrides=_overrides(opts))
    return run_node(prog, factory, args, until=lambda node: node.finished,
                    heartbeat_period=HEARTBEAT_PERIOD)


if __name__ == '__main__':
    raise SystemExit(main())
