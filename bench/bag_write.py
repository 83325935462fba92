#!/usr/bin/env python3
"""Bag writer: write speed, and what a SIGKILL leaves to each reader.

Speed: ``flexsat_ros.bag.BagWriter`` writes ``-n`` JointState messages shaped like the truth stream
(8 named joints, ~300 B of CDR) with the default chunk size and zstd; the figure is messages per
second of write() plus close() (best of ``--repeat``).  For scale, the same messages go through
``mcap.writer.Writer`` alone (no metadata.yaml, no crash safety).

Kill: a child process writes the same messages as fast as it can and is SIGKILLed after ``--kill-after``
of them; then the bag is opened by flexsat_ros.bag (scan of the unfinished file), by mcap's indexed
SeekingReader and by rosbags' AnyReader, and again by both after ``flexsat_ros.bag.recover`` (when the
tree has it).  A reader that refuses the bag counts -1.

    python bench/bag_write.py                 # 200000 messages, 3 repeats, kill after 50000
    python bench/bag_write.py --quick         # tiny case

Ends with one JSON line.
"""
from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as c  # noqa: E402

TOPIC = 'flexsat/truth'
TYPE = 'sensor_msgs/msg/JointState'
CHILD = r'''
import sys
from flexsat_ros.bag import BagWriter
sys.path.insert(0, sys.argv[3])
from bag_write import payloads
data = payloads(1000)
w = BagWriter(sys.argv[1])
w.add_topic('flexsat/truth', 'sensor_msgs/msg/JointState')
i, ready = 0, int(sys.argv[2])
while True:
    w.write('flexsat/truth', data[i % 1000], 1_000_000 * (i + 1))
    i += 1
    if i == ready:
        print('ready', flush=True)
'''


def payloads(n: int) -> list[bytes]:
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState
    names = ['pitch', 'p1', 'p2', 'p3', 'p4', 'p5', 'tip', 'disturbance']
    out = []
    for i in range(n):
        msg = JointState(name=names, position=[i * 1e-3 + k for k in range(8)],
                         velocity=[i * 2e-3] * 8, effort=[0.0] * 8)
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(1_000_000 * (i + 1), 1_000_000_000)
        out.append(serialize_message(msg))
    return out


def speed_flexsat(root: Path, data: list[bytes], n: int) -> float:
    from flexsat_ros.bag import BagWriter
    d = root / f'speed_{time.monotonic_ns()}'
    t0 = time.perf_counter()
    with BagWriter(d) as w:
        w.add_topic(TOPIC, TYPE)
        for i in range(n):
            w.write(TOPIC, data[i % len(data)], 1_000_000 * (i + 1))
    dt = time.perf_counter() - t0
    shutil.rmtree(d)
    return n / dt


def speed_mcap(root: Path, data: list[bytes], n: int) -> float:
    from mcap.writer import Writer
    path = root / f'plain_{time.monotonic_ns()}.mcap'
    t0 = time.perf_counter()
    with open(path, 'wb') as f:
        w = Writer(f, chunk_size=768 * 1024)
        w.start('ros2', 'bench')
        sid = w.register_schema(TYPE, 'ros2msg', b'')
        cid = w.register_channel(TOPIC, 'cdr', sid)
        for i in range(n):
            w.add_message(cid, 1_000_000 * (i + 1), data[i % len(data)], 1_000_000 * (i + 1))
        w.finish()
    dt = time.perf_counter() - t0
    path.unlink()
    return n / dt


def count_flexsat(bag: Path) -> int:
    from flexsat_ros.bag import read_bag
    try:
        return sum(1 for _ in read_bag(bag))
    except Exception:
        return -1


def count_indexed(bag: Path) -> int:
    from mcap.reader import SeekingReader
    try:
        total = 0
        for f in sorted(bag.glob('*.mcap')):
            with open(f, 'rb') as fh:
                total += sum(1 for _ in SeekingReader(fh).iter_messages())
        return total
    except Exception:
        return -1


def count_rosbags(bag: Path) -> int:
    from rosbags.highlevel import AnyReader
    try:
        with AnyReader([bag]) as r:
            return sum(1 for _ in r.messages())
    except Exception:
        return -1


def kill_test(root: Path, kill_after: int) -> dict:
    bag = root / 'killed'
    proc = subprocess.Popen([sys.executable, '-c', CHILD, str(bag), str(kill_after), str(c.BENCH_DIR)],
                            stdout=subprocess.PIPE, text=True, cwd=c.REPO)
    try:
        assert proc.stdout.readline().strip() == 'ready'
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    out = {'written_before_kill_at_least': kill_after, 'flexsat': count_flexsat(bag),
           'indexed_mcap': count_indexed(bag), 'rosbags': count_rosbags(bag)}
    try:
        from flexsat_ros.bag import recover
    except ImportError:
        return out
    recover(bag)
    out.update(recovered_flexsat=count_flexsat(bag), recovered_indexed_mcap=count_indexed(bag),
               recovered_rosbags=count_rosbags(bag))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('-n', type=int, default=200_000)
    ap.add_argument('--repeat', type=int, default=3)
    ap.add_argument('--kill-after', type=int, default=50_000)
    ap.add_argument('--quick', action='store_true')
    a = ap.parse_args()
    if a.quick:
        a.n, a.repeat, a.kill_after = 5000, 1, 4000
    data = payloads(1000)
    root = Path(tempfile.mkdtemp(prefix='flexsat_bag_write_'))
    try:
        fig = {'machine': c.machine(), 'messages': a.n, 'payload_bytes': len(data[0]),
               'flexsat_msgs_per_s': round(max(speed_flexsat(root, data, a.n) for _ in range(a.repeat))),
               'mcap_writer_msgs_per_s': round(max(speed_mcap(root, data, a.n) for _ in range(a.repeat))),
               'sigkill': kill_test(root, a.kill_after)}
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print(json.dumps(fig))
    return 0


if __name__ == '__main__':
    sys.exit(main())
