"""Child process for tests/test_bag.py: writes JointState messages into a bag until stopped.

usage: bag_writer_child.py BAG_DIR CHUNK_SIZE READY_AFTER [COPY_TO]

Message i has position [i] and log time 1_000_000 * (i + 1) ns. Prints "ready" after
READY_AFTER messages, then keeps writing. SIGINT/SIGTERM set a flag: the loop stops, the
writer closes and "closed N" is printed. A BagError from write (disk full) prints
"error <message>", then "kept N" after closing; with COPY_TO the bag directory is copied
there (the caller's tmpfs vanishes with its mount namespace).
"""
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
    bag_dir, chunk_size, ready_after = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    copy_to = sys.argv[4] if len(sys.argv) > 4 else None
    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    writer = BagWriter(bag_dir, chunk_size=chunk_size)
    writer.add_topic(TOPIC, 'sensor_msgs/msg/JointState')
    i = 0
    try:
        while not stop:
            msg = JointState(name=["pitch"], position=[float(i)], velocity=[0.5 * i],
                             effort=[0.0])
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(1_000_000 * (i + 1),
                                                                    1_000_000_000)
            writer.write(TOPIC, serialize_message(msg), 1_000_000 * (i + 1))
            i += 1
            if i == ready_after:
                print('ready', flush=True)
    except BagError as e:
        print('error', e, flush=True)
        try:
            writer.write(TOPIC, b'', 0)
        except BagError as again:
            print('again', again, flush=True)
        writer.close()
        if copy_to:
            shutil.copytree(bag_dir, copy_to)
        print('kept', bag_info(copy_to or bag_dir).message_count, flush=True)
        return 0
    writer.close()
    print('closed', i, flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
