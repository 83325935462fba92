#!/usr/bin/env python3
"""Transport limit: round trip of one loop step between two node processes.

A "pinger" process publishes ``sensor_msgs/JointState`` (one joint "pitch", stamped) on
``bench/ping`` with :data:`flexsat_ros.nodes.qos.LOOP_QOS`; a "ponger" process answers each one
with a ``geometry_msgs/WrenchStamped`` on ``bench/pong``; the pinger sends the next ping from
its pong callback.  After a warm-up it reports the round trip in microseconds (median, p99,
mean), the loop period, the cost of the publish calls and the CPU time of each process.
This is the fastest a lockstep plant/controller pair can step over ROS 2 on this machine.

    python bench/pingpong.py                      # default mode (node), 2000 round trips
    python bench/pingpong.py --mode spin -n 5000
    python bench/pingpong.py --recorder --extra   # + a third process subscribed to everything,
                                                  #   + one extra message per step to it
    python bench/pingpong.py --sim-time           # ponger use_sim_time, pinger publishes /clock
    python bench/pingpong.py --modes all --repeat 3   # the comparison table

The last line printed is JSON (one run: its result; several: ``{"runs": [...]}``).
Other benchmarks: ``from bench.pingpong import measure_round_trip``.

Modes (how both nodes wait for and run callbacks):
  spin       SingleThreadedExecutor, spin()/spin_until_future_complete()
  spin_once  loop of SingleThreadedExecutor.spin_once(timeout_sec=0.1)
  rclpy_spin_once  loop of rclpy.spin_once(node, timeout_sec=0.5) (global executor; adds and
             removes the node on every call)
  events     rclpy.experimental.EventsExecutor, always spun with a timeout
             (spin_until_future_complete(f, timeout_sec))
  node       (default) exactly the nodes' loop (flexsat_ros/nodes/spin.py run_node):
             make_executor() (EventsExecutor; FLEXSAT_EXECUTOR=single: SingleThreadedExecutor)
             and spin_once(timeout_sec=SPIN_TIMEOUT) while rclpy.ok(): the like-for-like
             baseline of bench/sil_loop.py
  multi      MultiThreadedExecutor (2 threads)
  raw        as spin, with raw=True subscriptions and rclpy.serialization by hand
             (--raw does the same for any mode)
  waitset    hand-written loop on rclpy's (private) WaitSet + take_message; no executor
  thread     pinger's main thread publishes and blocks on a threading.Event that the pong
             callback sets; a background thread spins (a synchronous "step()" API)

Every process runs on a leased ROS_DOMAIN_ID with localhost discovery and is stopped on exit,
error or signal (flexsat_ros.tools.processes).
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

if importlib.util.find_spec('flexsat_ros') is None:  # run from a checkout without an install
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flexsat_ros.tools.processes import ProcessSet, claim_domain_id, ros_env  # noqa: E402

PING = 'bench/ping'
PONG = 'bench/pong'
EXTRA = 'bench/extra'
MODES = ('spin', 'spin_once', 'rclpy_spin_once', 'events', 'node', 'multi', 'raw', 'waitset', 'thread')
DEFAULT_MODE = 'node'   # EventsExecutor spun as every flexsat node spins it (nodes/spin.py)
EXTRA_JOINTS = ('pitch', 'p1', 'p2', 'p3', 'p4', 'tip', 'disturbance', 'u')  # ~ truth topic


# ============================================================================ orchestration

def measure_round_trip(n: int = 2000, *, mode: str = DEFAULT_MODE, warmup: int = 200,
                       recorder: bool = False, extra: bool = False, sim_time: bool = False,
                       raw: bool = False, depth: int = 0, idle_s: float = 1.0,
                       timeout: float = 120.0,
                       env: dict | None = None) -> dict:
    """Run one ping-pong measurement in fresh processes; returns the pinger's result dict.

    Keys: ``rt_us`` {median, p99, mean, min, max}, ``period_us`` (wall time per step incl.
    everything), ``publish_us`` (ping publish call), ``extra_publish_us`` (with ``extra``),
    ``cpu_us_per_step`` {pinger, ponger[, recorder]}, ``idle_cpu_pct`` (CPU while spinning
    with no traffic for ``idle_s`` s; a busy-looping executor shows here), plus the settings.
    ``env``: environment for the processes (default: a freshly leased domain, localhost).
    """
    if mode not in MODES:
        raise ValueError(f'mode must be one of {MODES}')
    if n < 1 or warmup < 0:
        raise ValueError('need n >= 1 and warmup >= 0')
    lease = None
    if env is None:
        lease = claim_domain_id()
        env = ros_env(lease.domain_id)
    script = str(Path(__file__).resolve())
    common = (['--mode', mode, '--depth', str(depth)] + (['--sim-time'] if sim_time else [])
              + (['--raw'] if raw else []))
    try:
        with ProcessSet(env=env, stop_timeout=3.0) as procs:
            ponger = procs.start([sys.executable, script, '--role', 'ponger', *common,
                                  '--subscribers', '2' if recorder else '1'], name='ponger')
            peers = [ponger]
            if recorder:
                peers.append(procs.start(
                    [sys.executable, script, '--role', 'recorder', *common]
                    + (['--extra'] if extra else []), name='recorder'))
            pinger = procs.start(
                [sys.executable, script, '--role', 'pinger', *common, '-n', str(n),
                 '--warmup', str(warmup), '--idle', str(idle_s), '--timeout', str(timeout),
                 '--subscribers', str(len(peers)),
                 '--peer-pids', ','.join(f'{p.name}:{p.pid}' for p in peers)]
                + (['--extra'] if extra else []), name='pinger')
            try:
                rc = pinger.wait(timeout + 60)
            except Exception:
                raise RuntimeError(f'pinger did not finish:\n{pinger.output()[-3000:]}')
            for p in peers:
                if not p.running:
                    raise RuntimeError(f'{p.name} died (rc {p.returncode}):\n'
                                       f'{p.output()[-3000:]}')
            lines = [ln for ln in pinger.output().splitlines() if ln.startswith('{')]
            if rc != 0 or not lines:
                raise RuntimeError(f'pinger failed (rc {rc}):\n{pinger.output()[-3000:]}\n'
                                   f'ponger:\n{ponger.output()[-2000:]}')
            result = json.loads(lines[-1])
            if recorder:
                _wait_until_idle(peers[1].pid)   # let it drain its queues before SIGINT
            t0 = time.monotonic()
            codes = procs.stop()   # SIGINT: how cleanly and quickly do the nodes exit?
            result['peer_exit'] = {p.name: codes[p.name] for p in peers}
            result['peer_stop_s'] = round(time.monotonic() - t0, 2)
            if recorder:
                counts = [ln for ln in peers[1].output().splitlines()
                          if ln.startswith('recorded ')]
                got = json.loads(counts[-1].split(' ', 1)[1]) if counts else {}
                result['recorded'] = got
                # Sequence numbers 0 .. total-1 on every topic (extra: only if --extra).
                last = result['warmup'] + result['n'] - 1
                topics = [PING, PONG] + ([EXTRA] if extra else [])
                if got:
                    result['recorder_lost'] = {
                        'at_start': sum(got[t]['first'] or 0 for t in topics),
                        'midway': sum(got[t]['gaps'] for t in topics),
                        'at_end': sum(last - (got[t]['last'] if got[t]['last'] is not None
                                              else -1) for t in topics)}
            return result
    finally:
        if lease is not None:
            lease.release()


def _stats(values_ns: list[int]) -> dict:
    if not values_ns:
        return {}
    us = sorted(v / 1000.0 for v in values_ns)
    p99 = us[min(len(us) - 1, math.ceil(0.99 * len(us)) - 1)]
    return {'median': round(statistics.median(us), 1), 'p99': round(p99, 1),
            'mean': round(statistics.fmean(us), 1), 'min': round(us[0], 1),
            'max': round(us[-1], 1)}


def _wait_until_idle(pid: int, max_wait: float = 10.0) -> None:
    """Until process ``pid`` used < 2 % CPU in two consecutive 0.2 s windows."""
    deadline, quiet = time.monotonic() + max_wait, 0
    while quiet < 2 and time.monotonic() < deadline:
        c0 = _proc_cpu_s(pid)
        time.sleep(0.2)
        quiet = quiet + 1 if _proc_cpu_s(pid) - c0 < 0.004 else 0


def _proc_cpu_s(pid: int) -> float:
    with open(f'/proc/{pid}/stat', 'rb') as f:
        fields = f.read().rsplit(b')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')  # utime + stime


# ============================================================================ node processes

def _spin_until(executor_kind, node, executor, future, timeout, *, waitset=None):
    """Run callbacks until ``future`` is done or ``timeout`` s pass, in the given mode."""
    if executor_kind == 'waitset':
        waitset.run(until=future.done, timeout=timeout)
    elif executor_kind == 'spin_once':
        deadline = time.monotonic() + timeout
        while not future.done() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
    elif executor_kind == 'node':   # run_node's loop (flexsat_ros/nodes/spin.py)
        import rclpy
        from flexsat_ros.nodes.spin import SPIN_TIMEOUT
        deadline = time.monotonic() + timeout
        while rclpy.ok() and not future.done() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=SPIN_TIMEOUT)
    elif executor_kind == 'rclpy_spin_once':
        import rclpy
        deadline = time.monotonic() + timeout
        while not future.done() and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=min(0.5, max(0.0, deadline - time.monotonic())))
    elif executor_kind == 'thread':
        future_wait(future, timeout)
    else:
        executor.spin_until_future_complete(future, timeout_sec=timeout)


def future_wait(future, timeout):
    import threading
    done = threading.Event()
    future.add_done_callback(lambda _: done.set())
    done.wait(timeout)


class _WaitSetLoop:
    """Minimal subscription-only executor on rclpy's private WaitSet API (as used by
    rclpy.wait_for_message): wait, take, call the subscription's callback."""

    def __init__(self, node):
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
        from rclpy.signals import SignalHandlerGuardCondition
        self.node = node
        self.subs = list(node.subscriptions)
        self.sigint = SignalHandlerGuardCondition(context=node.context)
        self.ws = _rclpy.WaitSet(len(self.subs), 1, 0, 0, 0, 0, node.context.handle)

    def run(self, until=lambda: False, timeout=None):
        deadline = None if timeout is None else time.monotonic() + timeout
        ws, subs = self.ws, self.subs
        while not until():
            if deadline is not None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return
                wait_ns = int(min(left, 0.5) * 1e9)
            else:
                wait_ns = 500_000_000
            ws.clear_entities()
            for sub in subs:
                ws.add_subscription(sub.handle)
            ws.add_guard_condition(self.sigint.handle)
            ws.wait(wait_ns)
            if self.sigint.handle.pointer in ws.get_ready_entities('guard_condition'):
                raise KeyboardInterrupt
            ready = ws.get_ready_entities('subscription')
            for sub in subs:
                if sub.handle.pointer in ready:
                    taken = sub.handle.take_message(sub.msg_type, sub.raw)
                    if taken is not None:
                        sub.callback(taken[0])


def _loop_qos(args):
    """LOOP_QOS, or a copy with another history depth (--depth)."""
    from flexsat_ros.nodes.qos import LOOP_QOS
    if not args.depth:
        return LOOP_QOS
    from rclpy.qos import QoSProfile
    return QoSProfile(history=LOOP_QOS.history, depth=args.depth,
                      reliability=LOOP_QOS.reliability, durability=LOOP_QOS.durability)


def _make_node(name, args, *, sim_time=False):
    import rclpy
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    overrides = [Parameter('use_sim_time', Parameter.Type.BOOL, True)] if sim_time else []
    rclpy.init()
    return rclpy, Node(name, parameter_overrides=overrides)


def _make_executor(args, node):
    if args.mode == 'events':
        from rclpy.experimental import EventsExecutor
        executor = EventsExecutor()
    elif args.mode == 'node':
        from flexsat_ros.nodes.spin import make_executor
        executor = make_executor()
    elif args.mode == 'multi':
        from rclpy.executors import MultiThreadedExecutor
        executor = MultiThreadedExecutor(num_threads=2)
    elif args.mode in ('waitset', 'rclpy_spin_once'):
        return None
    else:
        from rclpy.executors import SingleThreadedExecutor
        executor = SingleThreadedExecutor()
    executor.add_node(node)
    return executor


def _serve_forever(args, node, executor):
    from rclpy.executors import ExternalShutdownException
    try:
        if args.mode == 'waitset':
            _WaitSetLoop(node).run()
        elif args.mode == 'spin_once':
            while True:
                executor.spin_once(timeout_sec=0.1)
        elif args.mode == 'node':
            import rclpy
            from flexsat_ros.nodes.spin import SPIN_TIMEOUT
            while rclpy.ok():
                executor.spin_once(timeout_sec=SPIN_TIMEOUT)
        elif args.mode == 'rclpy_spin_once':
            import rclpy
            while True:
                rclpy.spin_once(node, timeout_sec=0.5)
        elif args.mode == 'events':
            # rclpy 7.1's EventsExecutor busy-loops (~100% CPU) and dispatches nothing when
            # spun without a timeout (spin(), spin_once(), spin_until_future_complete(f));
            # with a timeout it works and idles.
            from rclpy.task import Future
            never = Future()
            while True:
                executor.spin_until_future_complete(never, timeout_sec=1.0)
        else:
            executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass


def role_ponger(args) -> int:
    from geometry_msgs.msg import WrenchStamped
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import JointState
    rclpy, node = _make_node('ponger', args, sim_time=args.sim_time)
    qos = _loop_qos(args)
    raw = args.raw or args.mode == 'raw'
    pub = node.create_publisher(WrenchStamped, PONG, qos)
    out = WrenchStamped()
    out.header.frame_id = 'body'

    matched = [False]

    def on_ping(msg):
        if not matched[0]:  # answer only once every pong reader (pinger, recorder) is matched
            if pub.get_subscription_count() < args.subscribers:
                return
            matched[0] = True
        if raw:
            msg = deserialize_message(msg, JointState)
        out.header.stamp = msg.header.stamp
        out.wrench.torque.z = -msg.position[0]
        if args.sim_time:  # what this node's clock says when the ping is handled
            out.wrench.force.x = float(node.get_clock().now().nanoseconds)
        pub.publish(serialize_message(out) if raw else out)

    node.create_subscription(JointState, PING, on_ping, qos, raw=raw)
    executor = _make_executor(args, node)
    print('ponger ready', flush=True)
    _serve_forever(args, node, executor)
    rclpy.try_shutdown()
    return 0


def role_recorder(args) -> int:
    """Subscribes (raw, like a bag recorder) to every loop topic and counts."""
    from geometry_msgs.msg import WrenchStamped
    from sensor_msgs.msg import JointState
    rclpy, node = _make_node('recorder', args, sim_time=args.sim_time)
    qos = _loop_qos(args)
    seen = {PING: set(), PONG: set(), EXTRA: set()}

    def counter(topic):
        def cb(data):  # CDR: 4-byte encapsulation, then header.stamp.sec (our sequence number)
            seen[topic].add(int.from_bytes(data[4:8], 'little', signed=True))
        return cb

    node.create_subscription(JointState, PING, counter(PING), qos, raw=True)
    node.create_subscription(WrenchStamped, PONG, counter(PONG), qos, raw=True)
    if args.extra:
        node.create_subscription(JointState, EXTRA, counter(EXTRA), qos, raw=True)
    executor = _make_executor(args, node)
    print('recorder ready', flush=True)
    _serve_forever(args, node, executor)
    print('recorded', json.dumps({
        topic: {'count': len(seqs), 'first': min(seqs, default=None),
                'last': max(seqs, default=None),
                'gaps': (max(seqs) - min(seqs) + 1 - len(seqs)) if seqs else 0}
        for topic, seqs in seen.items()}), flush=True)
    rclpy.try_shutdown()
    return 0


def role_pinger(args) -> int:
    import threading

    from geometry_msgs.msg import WrenchStamped
    from rclpy.serialization import deserialize_message, serialize_message
    from rclpy.task import Future
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    rclpy, node = _make_node('pinger', args)
    qos = _loop_qos(args)
    mode, raw = args.mode, args.raw or args.mode == 'raw'
    total = args.warmup + args.n
    peers = dict(item.split(':') for item in args.peer_pids.split(',') if item)

    ping_pub = node.create_publisher(JointState, PING, qos)
    clock_pub = node.create_publisher(Clock, '/clock', qos) if args.sim_time else None
    extra_pub = node.create_publisher(JointState, EXTRA, qos) if args.extra else None
    ping = JointState(name=['pitch'], position=[0.0], velocity=[0.0])
    ping.header.frame_id = 'body'
    clock = Clock()
    extra_msg = JointState(name=list(EXTRA_JOINTS), position=[0.0] * len(EXTRA_JOINTS),
                           velocity=[0.0] * len(EXTRA_JOINTS))

    state = {'expected': 0, 't_sent': 0, 'future': Future(), 'phase': 'discover'}
    rt_ns, publish_ns, extra_ns, clock_seen = [], [], [], []
    sent = {'ping': 0, 'extra': 0}
    event = threading.Event()

    def send(seq):
        if clock_pub is not None:
            clock.clock.sec, clock.clock.nanosec = divmod(seq * 1_000_000, 1_000_000_000)
            clock_pub.publish(clock)
        ping.header.stamp.sec = seq
        ping.position[0] = seq * 1e-3
        state['expected'] = seq
        out = serialize_message(ping) if raw else ping
        t0 = time.perf_counter_ns()
        state['t_sent'] = t0
        ping_pub.publish(out)
        sent['ping'] += 1
        if seq >= args.warmup:
            publish_ns.append(time.perf_counter_ns() - t0)

    def on_pong(msg):
        t = time.perf_counter_ns()
        if raw:
            msg = deserialize_message(msg, WrenchStamped)
        seq = msg.header.stamp.sec
        if seq != state['expected'] or state['future'].done():
            return  # a duplicate answer to a repeated warm-up ping
        if seq >= args.warmup:
            rt_ns.append(t - state['t_sent'])
            if clock_pub is not None:  # did the ponger see the /clock sent just before?
                clock_seen.append(msg.wrench.force.x == seq * 1_000_000)
        if extra_pub is not None:
            extra_msg.header.stamp = msg.header.stamp
            extra_msg.position[0] = msg.wrench.torque.z
            t0 = time.perf_counter_ns()
            extra_pub.publish(extra_msg)
            sent['extra'] += 1
            if seq >= args.warmup:
                extra_ns.append(time.perf_counter_ns() - t0)
        if mode == 'thread':
            event.set()
        elif seq + 1 >= total:
            state['future'].set_result(seq)
        elif state['phase'] == 'run':
            send(seq + 1)
        else:
            state['future'].set_result(seq)   # priming: first answer arrived

    node.create_subscription(WrenchStamped, PONG, on_pong, qos, raw=raw)
    executor = _make_executor(args, node)
    waitset = _WaitSetLoop(node) if mode == 'waitset' else None
    spinner = None
    if mode == 'thread':
        spinner = threading.Thread(target=_serve_forever, args=(args, node, executor),
                                   daemon=True)
        spinner.start()

    def spin_until(future, timeout):
        _spin_until(mode, node, executor, future, timeout, waitset=waitset)

    # Discovery: wait until every reader and the ponger's writer are matched ...
    deadline = time.monotonic() + 30
    never = Future()
    while (ping_pub.get_subscription_count() < args.subscribers
           or node.count_publishers(PONG) < 1
           or node.count_subscribers(PONG) < args.subscribers   # us (+ the recorder)
           or (extra_pub is not None and args.subscribers > 1
               and extra_pub.get_subscription_count() < 1)):
        if time.monotonic() > deadline:
            print('discovery timed out', file=sys.stderr)
            return 2
        spin_until(never, 0.05)
    # ... then ping 0 until the first pong proves the path works both ways.
    state['phase'] = 'prime'
    for _ in range(100):
        event.clear()
        send(0)
        if mode == 'thread':
            event.wait(0.2)
            if event.is_set():
                break
        else:
            spin_until(state['future'], 0.2)
            if state['future'].done():
                break
    else:
        print('no answer to ping 0', file=sys.stderr)
        return 2
    state['phase'] = 'run'
    state['future'] = Future()
    rt_ns.clear()
    publish_ns.clear()
    extra_ns.clear()
    clock_seen.clear()

    cpu0 = time.process_time()
    peer_cpu0 = {name: _proc_cpu_s(int(pid)) for name, pid in peers.items()}
    wall0 = time.perf_counter()
    if mode == 'thread':
        for seq in range(1, total):
            event.clear()
            send(seq)
            if not event.wait(args.timeout):
                print(f'no pong for {seq}', file=sys.stderr)
                return 2
    else:
        send(1)
        spin_until(state['future'], args.timeout)
        if not state['future'].done():
            print(f'timed out at ping {state["expected"]}', file=sys.stderr)
            return 2
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    peer_cpu = {name: _proc_cpu_s(int(pid)) - peer_cpu0[name] for name, pid in peers.items()}
    steps = total - 1

    # Idle: keep spinning with no traffic; a busy-looping executor burns CPU here.
    idle_cpu0 = time.process_time()
    idle_peer0 = {name: _proc_cpu_s(int(pid)) for name, pid in peers.items()}
    idle_wall0 = time.perf_counter()
    spin_until(never, args.idle)
    idle_wall = time.perf_counter() - idle_wall0
    idle = {'pinger': round(100 * (time.process_time() - idle_cpu0) / idle_wall, 1)}
    idle.update({name: round(100 * (_proc_cpu_s(int(pid)) - idle_peer0[name]) / idle_wall, 1)
                 for name, pid in peers.items()})

    rt = rt_ns[-args.n:]
    result = {
        'mode': mode, 'n': len(rt), 'warmup': args.warmup, 'recorder': args.subscribers > 1,
        'extra': args.extra, 'sim_time': args.sim_time, 'raw': raw, 'depth': args.depth,
        'rt_us': _stats(rt),
        'period_us': round(1e6 * wall / steps, 1),
        'publish_us': _stats(publish_ns),
        'cpu_us_per_step': {'pinger': round(1e6 * cpu / steps, 1),
                            **{k: round(1e6 * v / steps, 1) for k, v in peer_cpu.items()}},
        'idle_cpu_pct': idle,
        'sent': sent,
        'domain_id': int(os.environ.get('ROS_DOMAIN_ID', '0')),
    }
    if extra_ns:
        result['extra_publish_us'] = _stats(extra_ns)
    if clock_seen:  # fraction of pings handled with the ponger's clock already at this step
        result['sim_clock_current'] = round(sum(clock_seen) / len(clock_seen), 3)
    print(json.dumps(result), flush=True)
    rclpy.try_shutdown()          # wakes a spinning executor (thread mode) ...
    if spinner is not None:
        spinner.join(5.0)         # ... which must return before the interpreter exits
    return 0


# ============================================================================ command line

def _print_human(r: dict) -> None:
    flags = ' '.join(f for f in ('raw', 'recorder', 'extra', 'sim_time')
                     if r.get(f) and not (f == 'raw' and r['mode'] == 'raw'))
    rt, cpu = r['rt_us'], r['cpu_us_per_step']
    line = (f"{r['mode']:<15} {flags:<24} rt median {rt['median']:7.1f} us  p99 {rt['p99']:7.1f}"
            f"  mean {rt['mean']:7.1f}  | period {r['period_us']:7.1f} us"
            f"  publish {r['publish_us']['median']:5.1f} us")
    if 'extra_publish_us' in r:
        line += f"  extra publish {r['extra_publish_us']['median']:5.1f} us"
    line += '  | cpu/step ' + ' '.join(f'{k} {v:.0f}' for k, v in cpu.items())
    if r.get('recorder_lost') is not None:
        lost = r['recorder_lost']
        line += (f"  | recorder lost {lost['at_start']} at start, {lost['midway']} midway,"
                 f" {lost['at_end']} at end")
    line += '  | idle cpu% ' + ' '.join(f'{k} {v:.0f}' for k, v in r['idle_cpu_pct'].items())
    print(line, flush=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('-n', type=int, default=2000, help='measured round trips (2000)')
    parser.add_argument('--warmup', type=int, default=200, help='unmeasured round trips first')
    parser.add_argument('--mode', choices=MODES, default=DEFAULT_MODE)
    parser.add_argument('--modes', help='comma-separated modes to compare, or "all"')
    parser.add_argument('--repeat', type=int, default=1, help='runs per mode (interleaved)')
    parser.add_argument('--recorder', action='store_true',
                        help='third process subscribed (raw) to every topic')
    parser.add_argument('--extra', action='store_true',
                        help='pinger publishes one more JointState per step (bench/extra)')
    parser.add_argument('--raw', action='store_true',
                        help='raw=True subscriptions + rclpy.serialization (any mode)')
    parser.add_argument('--sim-time', action='store_true',
                        help='pinger publishes /clock each step; ponger use_sim_time')
    parser.add_argument('--depth', type=int, default=0,
                        help='history depth of every publisher and subscription '
                             '(default: that of LOOP_QOS)')
    parser.add_argument('--idle', type=float, default=1.0, help='idle CPU window [s]')
    parser.add_argument('--timeout', type=float, default=120.0)
    parser.add_argument('--role', choices=('pinger', 'ponger', 'recorder'), help=argparse.SUPPRESS)
    parser.add_argument('--subscribers', type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument('--peer-pids', default='', help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.role:
        return {'pinger': role_pinger, 'ponger': role_ponger,
                'recorder': role_recorder}[args.role](args)

    modes = [args.mode] if not args.modes else (
        list(MODES) if args.modes == 'all' else args.modes.split(','))
    runs = []
    with claim_domain_id() as lease:
        env = ros_env(lease.domain_id)
        for _ in range(args.repeat):
            for mode in modes:
                r = measure_round_trip(args.n, mode=mode, warmup=args.warmup,
                                       recorder=args.recorder, extra=args.extra,
                                       sim_time=args.sim_time, raw=args.raw,
                                       depth=args.depth,
                                       idle_s=args.idle,
                                       timeout=args.timeout, env=env)
                _print_human(r)
                runs.append(r)
    print(json.dumps(runs[0] if len(runs) == 1 else {'runs': runs}), flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
