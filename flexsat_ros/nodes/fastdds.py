"""A Fast DDS profile for this process: quick participant announcements (and writer heartbeats)."""
from __future__ import annotations

import os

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
