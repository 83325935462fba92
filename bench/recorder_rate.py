#!/usr/bin/env python3
"""Recorder: the highest message rate it records with zero loss.

A publisher process sends sensor_msgs/JointState shaped like the plant's truth stream (N = 5: 8 named
joints with position, velocity, effort) on flexsat/truth at a given rate for a few seconds; the recorder
(flexsat_ros.nodes.recorder, recording only that topic) writes its bag; the count in the bag
(flexsat_ros.bag.bag_info) is compared with the number sent. Rates increase until two in a row lose
messages. Each rate runs twice: with a publisher history depth of 10 (KEEP_LAST 10, reliable: a slow
reader loses what the writer overwrites; the loop's depth before LOOP_QOS became 1000) and with depth
1000 (LOOP_QOS now).
The publisher paces with sleep and catches up in bursts when late; it waits until the recorder has
acknowledged everything (wait_for_all_acked) before exiting, and the recorder is stopped (SIGINT) only
once it is idle, so a backlog it works off late still counts.

    python bench/recorder_rate.py                  # rates 250 .. 32000 /s, 3 s each, depths 10 and 1000
    python bench/recorder_rate.py --rates 1000,2000 --seconds 10
    python bench/recorder_rate.py --quick          # tiny case (the test)

Prints a table, updates bench/results.md (unless --no-write) and ends with one JSON line.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as c  # noqa: E402

from flexsat_ros.tools.processes import ProcessSet, claim_domain_id, node_command, ros_env  # noqa: E402

TOPIC = 'flexsat/truth'
JOINTS = ('pitch', 'p1', 'p2', 'p3', 'p4', 'p5', 'tip', 'disturbance')
RATES = (250, 500, 1000, 2000, 4000, 8000, 11000, 16000, 23000, 32000)


def role_publisher(a) -> int:
    import rclpy
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    rclpy.init()
    node = rclpy.create_node('bench_publisher')
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=a.depth, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
    pub = node.create_publisher(JointState, TOPIC, qos)
    deadline = time.monotonic() + 30
    while pub.get_subscription_count() < 1:
        if time.monotonic() > deadline:
            print('no subscriber', file=sys.stderr)
            return 2
        time.sleep(0.01)
    time.sleep(0.5)   # let the match settle both ways
    msg = JointState(name=list(JOINTS), position=[0.1] * len(JOINTS), velocity=[0.2] * len(JOINTS),
                     effort=[0.3] * len(JOINTS))
    n, rate = a.count, a.rate
    pub_ns = []
    t0 = time.perf_counter()
    for i in range(n):
        wait = t0 + i / rate - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        t_ns = 1_000_000_000 + i * 1000       # 1 us apart: a sequence number in the stamp
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t_ns, 1_000_000_000)
        msg.position[0] = float(i)
        p0 = time.perf_counter_ns()
        pub.publish(msg)
        pub_ns.append(time.perf_counter_ns() - p0)
    elapsed = time.perf_counter() - t0
    acked = pub.wait_for_all_acked(Duration(seconds=20))
    print(json.dumps({'sent': n, 'elapsed_s': elapsed, 'achieved_rate': n / elapsed, 'acked': bool(acked),
                      'publish_us': statistics.median(pub_ns) / 1000}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def one_rate(env, work: Path, rate: float, seconds: float, depth: int) -> dict:
    import yaml

    from flexsat_ros.bag import BagReader
    from flexsat_ros.interface import BAG_LOSS
    bag = work / f'bag_{rate:g}_{depth}'
    count = max(1, int(rate * seconds))
    with ProcessSet(env=env, log_dir=work / 'logs', stop_timeout=10.0) as procs:
        rec = procs.start(node_command('recorder', ['--ros-args', '-p', f'bag:={bag}',
                                                    '-p', f'topics:={TOPIC}']),
                          name='recorder', cwd=str(c.REPO))
        if not rec.wait_for_output('recording', 60):
            raise RuntimeError(f'recorder did not start:\n{rec.output()[-2000:]}')
        pub = procs.start([sys.executable, str(Path(__file__).resolve()), '--role', 'publisher',
                           '--rate', str(rate), '--count', str(count), '--depth', str(depth)],
                          name='publisher', cwd=str(c.REPO))
        meter = c.CpuMeter({'recorder': rec.pid, 'publisher': pub.pid})
        pub.wait(seconds * 3 + 60)
        cpu = meter.delta()
        foreign = meter.foreign_cores(sum(d['cpu_s'] for d in cpu.values() if d))
        lines = [ln for ln in pub.output().splitlines() if ln.startswith('{')]
        if pub.returncode != 0 or not lines:
            raise RuntimeError(f'publisher failed:\n{pub.output()[-2000:]}')
        res = json.loads(lines[-1])
        t_pub = res['elapsed_s']
        # Stop only once the recorder has worked off its backlog (its drain on SIGINT is bounded), so the
        # count measures what it can record, not how long it drains.
        t0 = time.monotonic()
        _wait_until_idle(rec.pid)
        drain = time.monotonic() - t0
        rec.stop()          # SIGINT: drain, finalize the bag
        procs.stop()
    with BagReader(bag) as reader:
        info = reader.info()
        loss = yaml.safe_load(reader.custom_data.get(BAG_LOSS) or '{}')
    got = sum(ti.message_count for t, ti in info.topics.items() if t.endswith(TOPIC))
    says = sum(v['lost'] for t, v in loss.items() if t.endswith(TOPIC))   # the recorder's own count
    shutil.rmtree(bag, ignore_errors=True)
    rcpu = cpu['recorder']['cpu_s'] if cpu.get('recorder') else None
    return {'rate': rate, 'depth': depth, 'sent': res['sent'], 'recorded': got, 'lost': res['sent'] - got,
            'achieved_rate': res['achieved_rate'], 'acked': res['acked'], 'publish_us': res['publish_us'],
            'recorder_cpu_pct': (100 * rcpu / t_pub) if rcpu is not None else None,
            'recorder_us_per_msg': (1e6 * rcpu / res['sent']) if rcpu is not None else None,
            'bag_complete': info.complete, 'foreign_cores': foreign, 'idle_after_s': drain,
            'recorder_counted_lost': says}


def _wait_until_idle(pid: int, max_wait: float = 30.0) -> None:
    """Until process ``pid`` used < 2 % CPU in two consecutive 0.2 s windows."""
    deadline, quiet = time.monotonic() + max_wait, 0
    while quiet < 2 and time.monotonic() < deadline:
        c0 = c.proc_cpu_s(pid)
        time.sleep(0.2)
        c1 = c.proc_cpu_s(pid)
        quiet = quiet + 1 if c0 is not None and c1 is not None and c1 - c0 < 0.004 else 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--rates', default=','.join(str(r) for r in RATES))
    ap.add_argument('--seconds', type=float, default=3.0, help='publishing time per rate (3)')
    ap.add_argument('--depths', default='10,1000', help='publisher history depths (10,1000)')
    ap.add_argument('--quick', action='store_true', help='tiny case: 200 /s for 1 s, depth 10')
    ap.add_argument('--no-write', action='store_true', help='do not update bench/results.md')
    ap.add_argument('--role', choices=('publisher',), help=argparse.SUPPRESS)
    ap.add_argument('--rate', type=float, help=argparse.SUPPRESS)
    ap.add_argument('--count', type=int, help=argparse.SUPPRESS)
    ap.add_argument('--depth', type=int, default=10, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.role:
        return role_publisher(a)
    if a.quick:
        a.rates, a.seconds, a.depths = '200', 1.0, '10'
    m = c.machine()
    print(f'machine: {c.machine_line(m)}', flush=True)
    rates = [float(x) for x in a.rates.split(',')]
    depths = [int(x) for x in a.depths.split(',')]
    results = {d: [] for d in depths}
    work = Path(tempfile.mkdtemp(prefix='flexsat_bench_rec_'))
    try:
        with claim_domain_id() as lease:
            env = ros_env(lease.domain_id, log_dir=str(work / 'ros_log'))
            env['PYTHONPATH'] = os.pathsep.join([str(c.REPO), *filter(None, [env.get('PYTHONPATH')])])
            for depth in depths:
                lossy = 0
                for rate in rates:
                    r = one_rate(env, work, rate, a.seconds, depth)
                    results[depth].append(r)
                    print(f"depth {depth:5d} rate {rate:7.0f}/s (achieved {r['achieved_rate']:7.0f}/s): sent "
                          f"{r['sent']}, recorded {r['recorded']}, lost {r['lost']} | recorder CPU "
                          f"{r['recorder_cpu_pct']:.0f} % ({r['recorder_us_per_msg']:.0f} us/msg), publish "
                          f"{r['publish_us']:.0f} us, recorder busy {r['idle_after_s']:.1f} s after | other jobs {r['foreign_cores']:.2f} cores", flush=True)
                    lossy = lossy + 1 if r['lost'] else 0
                    if lossy >= 2:
                        break
    finally:
        shutil.rmtree(work, ignore_errors=True)

    fig = {'topic': TOPIC, 'seconds_per_rate': a.seconds}
    for depth, rs in results.items():
        ok = []
        for r in rs:           # highest rate below which every rate was loss-free
            if r['lost']:
                break
            ok.append(r)
        fig[f'max_zero_loss_rate_depth{depth}'] = ok[-1]['rate'] if ok else None
        fig[f'max_zero_loss_achieved_depth{depth}'] = round(ok[-1]['achieved_rate']) if ok else None
        fig[f'runs_depth{depth}'] = [{k: (round(v, 1) if isinstance(v, float) else v) for k, v in r.items()
                                      if k in ('rate', 'achieved_rate', 'sent', 'lost', 'recorder_cpu_pct')}
                                     for r in rs]
    fig['load_avg_end'] = c.load_avg()
    if not a.no_write:
        rows = [[d, r['rate'], r['achieved_rate'], r['sent'], r['recorded'], r['lost'], r['recorder_cpu_pct'],
                 r['recorder_us_per_msg'], r['publish_us'], r['idle_after_s'], r['foreign_cores']]
                for d, rs in results.items() for r in rs]
        body = (f"One publisher, JointState of 8 named joints on `{TOPIC}`, {a.seconds:g} s per rate, the recorder "
                "recording only that topic; counts from bag_info.\n\n"
                + c.table(['writer depth', 'rate /s', 'achieved /s', 'sent', 'in bag', 'lost', 'recorder CPU %',
                           'recorder µs/msg', 'publish µs', 'recorder busy after s', 'other jobs (cores)'], rows)
                + '\n\nHighest zero-loss rate: ' + ', '.join(
                    f"writer depth {d}: {fig[f'max_zero_loss_rate_depth{d}']} /s" for d in results) + '.\n')
        c.update_results('recorder_rate', 'Recorder throughput (bench/recorder_rate.py)', body, m,
                         'python bench/recorder_rate.py ' + ' '.join(argv or sys.argv[1:]))
    c.print_json(fig)
    return 0


if __name__ == '__main__':
    sys.exit(main())
