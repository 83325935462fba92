"""A Fast DDS profile for this process: quick participant announcements and writer heartbeats, its log on stderr.

Every flexsat participant takes it (nodes through ``spin.run_node``; ``flexsat sil``'s watcher,
``flexsat regress``'s driver), unless the user names a profile file of their own.
"""
from __future__ import annotations

import hashlib
import os
import tempfile

ANNOUNCE_PERIOD = 0.2    # s: this participant re-announces itself this often (Fast DDS: 3 s)
HEARTBEAT_PERIOD = 0.1   # s: a reliable writer with unacknowledged data heartbeats this often (Fast DDS: 3 s)
PROFILE_VARS = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')

# Fast DDS's own log lines go to stderr (its default consumer writes them to stdout, into a command's
# --json output).
_FASTDDS_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <participant profile_name="flexsat_participant" is_default_profile="true">
      <rtps>
        <builtin>
          <discovery_config>
            <leaseAnnouncement><sec>0</sec><nanosec>{announce_ns}</nanosec></leaseAnnouncement>
          </discovery_config>
        </builtin>
      </rtps>
    </participant>
    <data_writer profile_name="flexsat_writer" is_default_profile="true">
      <times>
        <heartbeatPeriod><sec>0</sec><nanosec>{heartbeat_ns}</nanosec></heartbeatPeriod>
      </times>
    </data_writer>
  </profiles>
  <log>
    <use_default>FALSE</use_default>
    <consumer>
      <class>StdoutErrConsumer</class>
      <property><name>stderr_threshold</name><value>Log::Kind::Info</value></property>
    </consumer>
  </log>
</dds>
"""
_PREFIX = 'flexsat_fastdds_'


def _ours(path: str) -> bool:
    """A profile this module wrote (inherited from a flexsat parent), not the user's."""
    return os.path.dirname(path) == tempfile.gettempdir() and os.path.basename(path).startswith(_PREFIX)


def use_fastdds_profile(announce_period: float = ANNOUNCE_PERIOD,
                        heartbeat_period: float = HEARTBEAT_PERIOD) -> str | None:
    """Tune this process's Fast DDS participant; call before rclpy.init.

    Fast DDS re-announces a participant every 3 s; a participant started alongside others often
    misses their initial announcements and then learns of them only at their next announcement
    (measured: the lockstep plant waited 2.3-3.1 s for its peers; with 0.2 s, 0.1-0.35 s). A reliable
    writer's data is acknowledged at its next heartbeat, so a node that waits for its last messages
    to be acknowledged before it exits waited up to 3 s; with 0.1 s, that long at most.
    Only for rmw_fastrtps and only when the user has no profile file of their own (a profile
    inherited from a flexsat parent process is replaced). Returns the profile path (or None).
    """
    rmw = os.environ.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    named = [os.environ[k] for k in PROFILE_VARS if os.environ.get(k)]
    if not rmw.startswith('rmw_fastrtps') or any(not _ours(p) for p in named):
        return None
    text = _FASTDDS_PROFILE.format(announce_ns=int(announce_period * 1e9),
                                   heartbeat_ns=int(heartbeat_period * 1e9))
    # One file per distinct profile, shared and kept (a killed process leaves nothing behind).
    path = os.path.join(tempfile.gettempdir(), _PREFIX + hashlib.sha256(text.encode()).hexdigest()[:16] + '.xml')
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
    for key in PROFILE_VARS:
        os.environ.pop(key, None)
    os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = path
    return path
