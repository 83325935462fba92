"""metadata.yaml of a rosbag2 bag: the one reader, the atomic writer, its custom_data.

rosbag2 Jazzy writes version 9: ``rosbag2_bagfile_information`` with the topics and their counts, the
files and ``custom_data`` (string values; flexsat_ros keys in flexsat_ros.interface, BAG_*).
"""
from __future__ import annotations

import os
from pathlib import Path

import yaml

from .errors import BagError

VERSION = 9
STORAGE_ID = 'mcap'
NAME = 'metadata.yaml'
KEY = 'rosbag2_bagfile_information'


# libyaml's emitter and parser where PyYAML was built with it: the recorder rewrites metadata.yaml every
# flush (the pure-Python emitter took a sixth of its CPU in realtime runs), and reading a bag parses it.
_DUMPER = getattr(yaml, 'CSafeDumper', yaml.SafeDumper)
_LOADER = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)


def dump(data) -> str:
    return yaml.dump(data, Dumper=_DUMPER, default_flow_style=False, sort_keys=False, allow_unicode=True)


def parse(text: str, where: str) -> dict:
    """The rosbag2_bagfile_information mapping of a metadata text; BagError if it is not one."""
    try:
        doc = yaml.load(text, Loader=_LOADER)
    except yaml.YAMLError as exc:
        raise BagError(f'{where} is not valid rosbag2 metadata: not YAML '
                       f'({" ".join(str(getattr(exc, "problem", exc)).split())})') from None
    info = doc.get(KEY) if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        raise BagError(f'{where} is not valid rosbag2 metadata: no {KEY} mapping')
    return info


def read(bag_dir) -> dict | None:
    """The bag's metadata (rosbag2_bagfile_information), None without metadata.yaml.

    BagError (one line) for an unreadable file, bytes that are not UTF-8 or YAML that is not rosbag2's.
    """
    path = Path(bag_dir) / NAME
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise BagError(f'cannot read {path}: {exc.strerror}') from None
    try:
        text = raw.decode('utf-8')
    except UnicodeDecodeError as exc:
        raise BagError(f'{path} is not valid rosbag2 metadata: byte {exc.start} is not UTF-8') from None
    return parse(text, str(path))


def custom_data(info: dict | None) -> dict[str, str]:
    data = (info or {}).get('custom_data') or {}
    return {str(k): str(v) for k, v in data.items()} if isinstance(data, dict) else {}


def write(bag_dir, info: dict) -> None:
    """Write metadata.yaml atomically (temp file + os.replace); OSError is the caller's."""
    bag_dir = Path(bag_dir)
    tmp = bag_dir / (NAME + '.tmp')
    try:
        with open(tmp, 'w', encoding='utf-8') as f:
            f.write(dump({KEY: info}))
        os.replace(tmp, bag_dir / NAME)
    except OSError:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise


def build(topics: list[dict], files: list[dict], custom: dict[str, str]) -> dict:
    """Version-9 metadata from per-topic entries {name, type, qos, type_hash, count} and per-file
    entries {path, start, end, count} (times in ns; start None for a file without messages)."""
    spans = [f for f in files if f['count']]
    start = min((f['start'] for f in spans), default=0)
    end = max((f['end'] for f in spans), default=0)
    return {
        'version': VERSION,
        'storage_identifier': STORAGE_ID,
        'duration': {'nanoseconds': end - start},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': sum(f['count'] for f in files),
        'topics_with_message_count': [
            {'topic_metadata': {'name': t['name'], 'type': t['type'], 'serialization_format': 'cdr',
                                'offered_qos_profiles': t['qos'],
                                'type_description_hash': t['type_hash']},
             'message_count': t['count']}
            for t in topics],
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [f['path'] for f in files],
        'files': [{'path': f['path'],
                   'starting_time': {'nanoseconds_since_epoch': f['start'] or 0},
                   'duration': {'nanoseconds': (f['end'] or 0) - (f['start'] or 0)},
                   'message_count': f['count']} for f in files],
        'custom_data': dict(custom) or None,
        'ros_distro': os.environ.get('ROS_DISTRO') or 'jazzy',
    }
