"""What a rosbag2 MCAP channel carries besides the bytes: the ``ros2msg`` schema text, the type's
RIHS01 hash and the offered-QoS YAML, all from the installed interface files (no rclpy import)."""
from __future__ import annotations

import json
import os
import re
import sys
from pathlib import Path

import yaml

from ..interface import split_type

_DELIMITER = '=' * 80
_INFINITE = {'sec': 9223372036, 'nsec': 854775807}  # RMW_DURATION_INFINITE
_PRIMITIVES = frozenset((
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring'))


def full_type(type_name: str) -> str:
    """'pkg/Type' or 'pkg/msg/Type' -> 'pkg/msg/Type' (ValueError if neither)."""
    pkg, name = split_type(type_name)
    return f'{pkg}/msg/{name}'


def _share_dirs() -> list[Path]:
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    prefixes.append(sys.prefix)
    out: list[Path] = []
    for p in prefixes:
        d = Path(p) / 'share'
        if d not in out:
            out.append(d)
    return out


def _interface_file(type_name: str, ext: str) -> Path | None:
    pkg, name = split_type(type_name)
    for share in _share_dirs():
        f = share / pkg / 'msg' / f'{name}{ext}'
        if f.is_file():
            return f
    return None


def _msg_dependencies(text: str, package: str) -> list[str]:
    """Non-primitive field types of a .msg text, as sorted 'pkg/Type' names."""
    deps = set()
    for line in text.splitlines():
        words = line.split()
        if len(words) < 2 or words[0].startswith('#'):
            continue
        base = re.match(r'[A-Za-z0-9_/]*', words[0]).group(0)
        if not base or base in _PRIMITIVES:
            continue
        if '/' not in base:
            deps.add(f'{package}/{base}')
            continue
        try:
            pkg, name = split_type(base)
        except ValueError:
            raise ValueError(f'cannot parse field type {words[0]!r} in {package}') from None
        deps.add(f'{pkg}/{name}')
    return sorted(deps)


def message_definition(type_name: str) -> str:
    """Full ``ros2msg`` schema text of ``type_name`` (e.g. 'sensor_msgs/msg/JointState').

    The type's .msg text, then each dependency once, depth-first in sorted order, as
    ``"\\n" + "="*80 + "\\nMSG: pkg/Type\\n" + text`` (as rosbag2's local definition source).
    Raises ValueError naming the type if a .msg file is not installed.
    """
    seen: set[str] = set()

    def expand(name: str, depth: int) -> str:
        if depth > 50:
            raise ValueError(f'message definition of {type_name!r} nests too deep')
        f = _interface_file(name, '.msg')
        if f is None:
            raise ValueError(f'no .msg definition found for {name!r} (needed by {type_name!r}); '
                             f'searched {", ".join(str(d) for d in _share_dirs())}')
        out = text = f.read_text(encoding='utf-8')
        for dep in _msg_dependencies(text, split_type(name)[0]):
            if dep not in seen:
                seen.add(dep)
                out += f'\n{_DELIMITER}\nMSG: {dep}\n' + expand(dep, depth + 1)
        return out

    return expand(type_name, 0)


def type_description_hash(type_name: str) -> str:
    """The type's RIHS01 hash from the installed type description .json, or '' if absent."""
    f = _interface_file(type_name, '.json')
    if f is None:
        return ''
    full = full_type(type_name)
    try:
        for entry in json.loads(f.read_text(encoding='utf-8')).get('type_hashes', []):
            if entry.get('type_name') == full:
                return str(entry.get('hash_string', ''))
    except (OSError, ValueError, AttributeError):
        pass
    return ''


def _policy_name(value, default: str) -> str:
    if value is None:
        return default
    if isinstance(value, str):
        return value.lower()
    name = getattr(value, 'name', None)  # rclpy policy enums
    if name is None:
        raise ValueError(f'QoS policy must be a name or enum, got {value!r}')
    return name.lower()


def _qos_time(value) -> dict:
    if value is None:
        return dict(_INFINITE)
    if isinstance(value, dict):
        return {'sec': int(value['sec']), 'nsec': int(value['nsec'])}
    ns = int(getattr(value, 'nanoseconds', value))  # rclpy Duration or int nanoseconds
    return {'sec': ns // 1_000_000_000, 'nsec': ns % 1_000_000_000}


def _qos_dict(p) -> dict:
    get = p.get if isinstance(p, dict) else (lambda k, d=None: getattr(p, k, d))
    return {
        'history': _policy_name(get('history'), 'keep_last'),
        'depth': int(get('depth') if get('depth') is not None else 10),
        'reliability': _policy_name(get('reliability'), 'reliable'),
        'durability': _policy_name(get('durability'), 'volatile'),
        'deadline': _qos_time(get('deadline')),
        'lifespan': _qos_time(get('lifespan')),
        'liveliness': _policy_name(get('liveliness'), 'automatic'),
        'liveliness_lease_duration': _qos_time(get('liveliness_lease_duration')),
        'avoid_ros_namespace_conventions': bool(get('avoid_ros_namespace_conventions', False)),
    }


def qos_profiles_yaml(*profiles) -> str:
    """Offered-QoS YAML (rosbag2 v9 form: policy names, {sec, nsec} times) for add_topic.

    Each profile is an rclpy ``QoSProfile`` (read by attribute) or a dict with the same
    keys; missing policies default to keep_last/10/reliable/volatile/automatic, times to
    infinite; a zero rclpy Duration stays {sec: 0, nsec: 0} (default).
    """
    return yaml.safe_dump([_qos_dict(p) for p in profiles], default_flow_style=False,
                          sort_keys=False)


def parse_qos_yaml(text: str) -> list:
    """The list of offered QoS mappings in ``text`` ('' -> [])."""
    if not text or not text.strip():
        return []
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ValueError(f'offered QoS profiles are not valid YAML: {e}') from None
    if isinstance(data, dict):
        data = [data]
    if not isinstance(data, list) or not all(isinstance(d, dict) for d in data):
        raise ValueError('offered QoS profiles must be a YAML list of mappings')
    return data
