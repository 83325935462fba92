"""Child process for tests/test_bag.py: writes JointState messages into a bag until stopped.

usage: bag_writer_child.py BAG_DIR CHUNK_SIZE READY_AFTER [--max-bag-size BYTES]
                           [--copy-to DIR] [--default-sigint]

Message i has position [i] and log time 1_000_000 * (i + 1) ns. Prints "ready" after
READY_AFTER messages, then keeps writing. SIGINT/SIGTERM set a flag: the loop stops, the
writer closes and "closed N" is printed. With --default-sigint, SIGINT keeps Python's
KeyboardInterrupt (raised wherever the loop is, usually inside write()); it is caught
around the loop and the writer closed the same way. A BagError from write (disk full)
prints "error <message>", "again <message>" for one more write, then "kept N" after
closing; --copy-to copies the bag there first (a private tmpfs vanishes with its mount
namespace).
"""
import argparse
import shutil
import signal
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rclpy.serialization import serialize_message  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from flexsat_ros.bag import BagError, BagWriter, bag_info  # noqa: E402

TOPIC = 'flexsat/measurement'


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument('bag_dir')
    ap.add_argument('chunk_size', type=int)
    ap.add_argument('ready_after', type=int)
    ap.add_argument('--max-bag-size', type=int, default=0)
    ap.add_argument('--copy-to')
    ap.add_argument('--default-sigint', action='store_true')
    args = ap.parse_args()
    stop = []
    if not args.default_sigint:
        signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    writer = BagWriter(args.bag_dir, chunk_size=args.chunk_size, max_bag_size=args.max_bag_size)
    writer.add_topic(TOPIC, 'sensor_msgs/msg/JointState')
    i = 0
    try:
        while not stop:
            msg = JointState(name=['pitch'], position=[float(i)], velocity=[0.5 * i],
                             effort=[0.0])
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(1_000_000 * (i + 1),
                                                                    1_000_000_000)
            writer.write(TOPIC, serialize_message(msg), 1_000_000 * (i + 1))
            i += 1
            if i == args.ready_after:
                print('ready', flush=True)
    except KeyboardInterrupt:
        pass
    except BagError as e:
        print('error', e, flush=True)
        try:
            writer.write(TOPIC, b'', 0)
        except BagError as again:
            print('again', again, flush=True)
        writer.close()
        if args.copy_to:
            shutil.copytree(args.bag_dir, args.copy_to)
        print('kept', bag_info(args.copy_to or args.bag_dir).message_count, flush=True)
        return 0
    writer.close()
    print('closed', writer.message_count, flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
