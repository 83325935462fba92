"""A recorded run, loaded from its bag: the report.Trajectory and the run's parameters.

The bag alone is enough: the loop topics give the trajectory (truth -> psi, modes, tip on the
state grid t_0..t_K; reference -> v; torque -> u and controller state -> e, ky_hat, U_hat on the
control grid t_0..t_(K-1)), and the recorder's ``custom_data`` (see nodes/recorder.py) gives the
parameters the nodes ran with. Repeated samples (a lockstep plant resending an unanswered sample,
the reference resending, the controller answering a repeat) are counted once, by stamp: the first
one recorded. A bag cut short (recorder killed) gives the samples it holds.

    tr, values = load('bags/A1_...')            # what `flexsat sil` / `flexsat report` use
    run = load_run('bags/A1_...')               # plus case, counts, raw streams, topic names
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from . import bag as bagmod
from . import interface as m
from . import params
from .tools.report import Trajectory

RUN_PARAMS_KEY, RUN_CASE_KEY = m.BAG_RUN_PARAMS, m.BAG_CASE
ROLES = {role: t.name for role, t in m.ROLES.items()}
TYPES = {role: t.type for role, t in m.ROLES.items()}


class RunDataError(bagmod.BagError):
    """The bag opens but does not hold a flexsat run (topics missing, wrong types, no samples)."""


def bag_metadata(bag_dir) -> dict:
    """The rosbag2_bagfile_information mapping of metadata.yaml ({} if absent or unreadable)."""
    path = Path(bag_dir) / 'metadata.yaml'
    try:
        doc = yaml.safe_load(path.read_text(encoding='utf-8'))
        info = doc['rosbag2_bagfile_information']
        return info if isinstance(info, dict) else {}
    except (OSError, yaml.YAMLError, KeyError, TypeError):
        return {}


def _mcap_custom_data(bag_dir) -> dict:
    """custom_data from the rosbag2 metadata record of the first .mcap file (no metadata.yaml)."""
    from mcap.records import Metadata
    from mcap.stream_reader import StreamReader
    for f in sorted(Path(bag_dir).glob('*.mcap')):
        try:
            with open(f, 'rb') as fh:
                for record in StreamReader(fh, skip_magic=False).records:
                    if isinstance(record, Metadata) and record.name == 'rosbag2':
                        doc = yaml.safe_load(record.metadata.get('serialized_metadata', ''))
                        return (doc or {}).get('custom_data') or {}
        except Exception:  # truncated or foreign file: no custom data from it
            continue
    return {}


def custom_data(bag_dir) -> dict[str, str]:
    """The bag's custom_data (metadata.yaml, else the MCAP rosbag2 metadata record)."""
    data = bag_metadata(bag_dir).get('custom_data')
    if not data:
        data = _mcap_custom_data(bag_dir)
    return {str(k): str(v) for k, v in (data or {}).items()}


def parse_run_params(text: str) -> dict[str, Any]:
    """Values of table parameters in a ROS params YAML text (other names are ignored)."""
    try:
        doc = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        raise RunDataError(f'run parameters in the bag are not YAML: {exc}') from None
    out: dict[str, Any] = {}
    if not isinstance(doc, dict):
        raise RunDataError('run parameters in the bag are not a ROS params mapping')
    for body in doc.values():
        if not isinstance(body, dict) or not isinstance(body.get('ros__parameters'), dict):
            continue
        for name, value in body['ros__parameters'].items():
            if name in params.BY_NAME:
                try:
                    out[name] = params.check(name, value)
                except params.ParameterError as exc:
                    raise RunDataError(f'run parameters in the bag: {exc}') from None
    return out


def run_parameters(bag_dir) -> tuple[dict[str, Any], bool]:
    """(values, found): defaults overlaid by the bag's run parameters; found False if none."""
    values = params.defaults()
    text = custom_data(bag_dir).get(RUN_PARAMS_KEY)
    if not text:
        return values, False
    values.update(parse_run_params(text))
    return values, True


def find_topic(topics, relative: str) -> str | None:
    """The bag topic for a loop topic name: '/x', 'x', or the one '/ns/x'."""
    names = list(topics)
    for candidate in ('/' + relative.lstrip('/'), relative):
        if candidate in names:
            return candidate
    tail = [t for t in names if t.endswith('/' + relative.lstrip('/'))]
    return tail[0] if len(tail) == 1 else None


def loop_topics(info: bagmod.BagInfo, roles=ROLES) -> dict[str, str]:
    """role -> bag topic name for each loop topic present, its type checked."""
    out = {}
    for role in roles:
        name = find_topic(info.topics, ROLES[role])
        if name is None:
            continue
        got = info.topics[name].type_name
        if got != TYPES[role]:
            raise RunDataError(f'{name} has type {got}, expected {TYPES[role]}')
        out[role] = name
    return out


def _msg_class(role: str):
    pkg, _, name = TYPES[role].split('/')
    import importlib
    return getattr(importlib.import_module(f'{pkg}.msg'), name)


def read_streams(bag_dir, roles=tuple(ROLES)) -> tuple[dict[str, dict[int, Any]], bagmod.BagInfo,
                                                       dict[str, str]]:
    """Decoded loop messages by role, each {stamp ns: first message with that stamp} in order."""
    from rclpy.serialization import deserialize_message
    with bagmod.BagReader(bag_dir) as reader:
        info = reader.info()
        names = loop_topics(info, roles)
        by_topic = {names[r]: r for r in roles if r in names}
        classes = {r: _msg_class(r) for r in by_topic.values()}
        streams: dict[str, dict[int, Any]] = {r: {} for r in by_topic.values()}
        for msg in reader.messages(list(by_topic)):
            role = by_topic[msg.topic]
            try:
                decoded = deserialize_message(msg.data, classes[role])
            except Exception as exc:
                raise RunDataError(f'{msg.topic}: a message does not decode as '
                                   f'{TYPES[role]}: {exc}') from None
            stamp = m.to_ns(decoded.clock if role == 'clock' else decoded.header.stamp)
            streams[role].setdefault(stamp, decoded)
    return streams, info, names


@dataclass
class RecordedRun:
    bag: str
    trajectory: Trajectory
    values: dict                    # resolved parameters: defaults + the bag's run parameters
    run_params_found: bool          # False: values are defaults with N, rate, duration inferred
    case: str | None                # from the bag's custom_data, if the recorder was told
    info: bagmod.BagInfo
    topics: dict[str, str]          # role -> bag topic
    streams: dict = field(repr=False, default_factory=dict)   # role -> {stamp: message}

    @property
    def num_modes(self) -> int:
        return int(self.trajectory.modes.shape[1])


def load_run(bag_dir) -> RecordedRun:
    """Read a recorded run. BagError (or its RunDataError) says what is missing or wrong."""
    bag_dir = str(bag_dir)
    streams, info, names = read_streams(bag_dir)
    for role in ('truth', 'reference', 'torque', 'controller_state'):
        if role not in names:
            raise RunDataError(f'{bag_dir}: no {ROLES[role]} topic in the bag '
                               f'(has: {", ".join(sorted(info.topics)) or "nothing"})')
    truth, ref = streams['truth'], streams['reference']
    torque, state = streams['torque'], streams['controller_state']
    t_x = sorted(set(truth) & set(ref))
    t_u = sorted(set(torque) & set(state))
    if not t_x or not t_u:
        raise RunDataError(f'{bag_dir}: no complete sample (truth {len(truth)}, reference '
                           f'{len(ref)}, torque {len(torque)}, controller state {len(state)})')
    first = truth[t_x[0]]
    N = len(first.name) - 3
    if N < 1 or list(first.name) != m.truth_names(N):
        raise RunDataError(f'{names["truth"]}: joint names {list(first.name)} are not '
                           'pitch, p1..pN, tip, disturbance')
    X = np.array([truth[t].position[:N + 2] for t in t_x], dtype=float)
    V = np.array([[ref[t].vector.x, ref[t].vector.y, ref[t].vector.z] for t in t_x], dtype=float)
    u = np.array([torque[t].wrench.torque.z for t in t_u], dtype=float)
    S = np.array([state[t].position[:5] for t in t_u], dtype=float)
    tr = Trajectory(t=np.array(t_x, dtype=float) * 1e-9, psi=X[:, 0], v=V, tip=X[:, N + 1],
                    modes=X[:, 1:N + 1], t_u=np.array(t_u, dtype=float) * 1e-9, u=u, e=S[:, 0],
                    ky_hat=S[:, 1], U_hat=S[:, 2:5])
    values, found = run_parameters(bag_dir)
    if not found:   # what the streams tell
        values['num_modes'] = N
        if len(t_x) > 1:
            values['rate_hz'] = 1e9 / float(np.median(np.diff(t_x)))
        values['duration'] = t_x[-1] * 1e-9 or values['duration']
    elif values['num_modes'] != N:
        raise RunDataError(f'{bag_dir}: run parameters say num_modes = {values["num_modes"]}, '
                           f'the truth stream has {N} modes')
    case = custom_data(bag_dir).get(RUN_CASE_KEY) or None
    return RecordedRun(bag_dir, tr, values, found, case, info, names, streams)


def load(bag_dir) -> tuple[Trajectory, dict]:
    """(trajectory, resolved parameters) of the run recorded in ``bag_dir``."""
    run = load_run(bag_dir)
    return run.trajectory, run.values


__all__ = ['RecordedRun', 'RunDataError', 'load', 'load_run', 'read_streams', 'run_parameters',
           'custom_data', 'parse_run_params', 'find_topic', 'loop_topics', 'bag_metadata']
