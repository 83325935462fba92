"""A recorded run, loaded from its bag: the Trajectory, the run's parameters, and whether to trust it.

The bag alone is enough: the loop topics give the trajectory (truth -> psi, modes, tip on the state grid
t_0..t_K; reference -> v; torque -> u and controller state -> e, ky_hat, U_hat on the control grid
t_0..t_(K-1)), the recorder's custom_data (interface.BAG_*) the parameters the nodes ran with, its loss
counts and its verdict, and /diagnostics the plant's final status. Repeated samples (a lockstep plant
resending an unanswered sample, the controller answering a repeat) are counted once, by stamp: the first
one recorded. A bag cut short (recorder killed) gives the samples it holds, and says it is partial.

What the loop used, not whatever was recorded: a message the nodes' boundary checks (nodes/checks.py)
reject is set aside, counted by topic and reason, as the node receiving it did. The run's own node
publishes one message per stamp (its repeats byte for byte), so a second, different well-formed message
for a stamp is foreign loop traffic: counted, and the verdict is unhealthy. Where the plant's own record
tells which one it took (truth: the pitch it measured, the torque it applied), that one is used.

    run = load_run('bags/A1_...')     # trajectory, values, case, info, verdict()
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import yaml

from .. import interface as m
from .. import params
from ..nodes import checks
from ..trajectory import Trajectory, deflection_at_Lb
from .errors import BagError
from .read import BagInfo, BagReader

EVENTS = {'diagnostics': m.DIAGNOSTICS, 'run': m.RUN, 'parameter_events': m.PARAMETER_EVENTS}
CHECKS = {'measurement': checks.measurement, 'reference': checks.reference, 'torque': checks.torque}


class RunDataError(BagError):
    """The bag opens but does not hold a flexsat run (topics missing, wrong types, no samples)."""


def run_parameters(custom: dict[str, str]) -> tuple[dict[str, Any], bool]:
    """(values, found): defaults overlaid by the bag's run parameters; found False if none."""
    values = params.defaults()
    text = custom.get(m.BAG_RUN_PARAMS)
    if not text:
        return values, False
    try:
        values.update(params.parse_params_yaml(text, 'run parameters in the bag', strict=False))
    except params.ParameterError as exc:
        raise RunDataError(str(exc)) from None
    return values, True


def find_topic(topics, relative: str) -> str | None:
    """The bag topic for a topic name: '/x', 'x', or the one '/ns/x'."""
    names = list(topics)
    for candidate in ('/' + relative.lstrip('/'), relative):
        if candidate in names:
            return candidate
    tail = [t for t in names if t.endswith('/' + relative.lstrip('/'))]
    return tail[0] if len(tail) == 1 else None


def _topics(info: BagInfo, wanted: dict[str, m.Topic]) -> dict[str, str]:
    """role -> bag topic name for each wanted topic present, its type checked."""
    out = {}
    for role, topic in wanted.items():
        name = find_topic(info.topics, topic.name)
        if name is None:
            continue
        if (got := info.topics[name].type_name) != topic.type:
            raise RunDataError(f'{name} has type {got}, expected {topic.type}')
        out[role] = name
    return out


def _msg_class(type_name: str):
    pkg, name = m.split_type(type_name)
    return getattr(importlib.import_module(f'{pkg}.msg'), name)


@dataclass
class Streams:
    """Decoded messages of a bag: loop roles by stamp (first one recorded), events as recorded."""
    samples: dict[str, dict[int, Any]]          # role -> {stamp ns: message}
    published: dict[str, dict[int, int]]        # role -> {stamp ns: publish time ns of that message}
    events: dict[str, list]                     # 'diagnostics' | 'run' | 'parameter_events' -> [(msg, ...)]
    info: BagInfo
    topics: dict[str, str]                      # role -> bag topic
    custom: dict[str, str]
    set_aside: dict[str, dict[str, int]] = field(default_factory=dict)   # bag topic -> {reason: messages}
    conflicts: dict[str, int] = field(default_factory=dict)   # bag topic -> stamps with a second message


def read_streams(bag_dir, roles=tuple(m.ROLES), events=tuple(EVENTS)) -> Streams:
    """Decode the loop topics of ``roles`` and the event topics of ``events`` from one pass over the bag.

    Events are (message, publish time ns) in log-time order."""
    from rclpy.serialization import deserialize_message
    with BagReader(bag_dir) as reader:
        info = reader.info()
        custom = reader.custom_data
        wanted = {r: m.ROLES[r] for r in roles} | {e: EVENTS[e] for e in events}
        names = _topics(info, wanted)
        by_topic = {name: role for role, name in names.items()}
        classes = {role: _msg_class(wanted[role].type) for role in names}
        samples: dict[str, dict[int, Any]] = {r: {} for r in roles if r in names}
        published: dict[str, dict[int, int]] = {r: {} for r in samples}
        got_events: dict[str, list] = {e: [] for e in events}
        set_aside: dict[str, dict[str, int]] = {}
        others: dict[str, dict[int, list]] = {r: {} for r in samples}   # different messages per stamp
        first_data: dict[str, dict[int, bytes]] = {r: {} for r in samples}
        for msg in reader.messages(list(by_topic)):
            role = by_topic[msg.topic]
            try:
                decoded = deserialize_message(msg.data, classes[role])
            except Exception as exc:
                raise RunDataError(f'{msg.topic}: a message does not decode as {wanted[role].type}: '
                                   f'{exc}') from None
            if role in got_events:
                got_events[role].append((decoded, msg.publish_time_ns))
                continue
            if role in CHECKS:
                try:
                    CHECKS[role](decoded)
                except checks.Invalid as exc:
                    reasons = set_aside.setdefault(msg.topic, {})
                    reasons[exc.reason] = reasons.get(exc.reason, 0) + 1
                    continue
            stamp = m.to_ns(decoded.clock if role == 'clock' else decoded.header.stamp)
            if stamp not in samples[role]:
                samples[role][stamp] = decoded
                published[role][stamp] = msg.publish_time_ns
                first_data[role][stamp] = bytes(msg.data)
            elif bytes(msg.data) != first_data[role][stamp]:
                others[role].setdefault(stamp, []).append(decoded)
    _take_the_plants(samples, others)
    conflicts = {names[r]: len(o) for r, o in others.items() if o}
    return Streams(samples, published, got_events, info, names, custom, set_aside, conflicts)


def _take_the_plants(samples: dict, others: dict) -> None:
    """At a stamp with two different messages, the measurement and torque the plant's truth records."""
    truth = samples.get('truth', {})
    own = {'measurement': lambda msg, x: checks.measurement(msg)[1:] == (x.position[0], x.velocity[0]),
           'torque': lambda msg, x: checks.torque(msg)[1] == x.effort[0]}
    for role, is_own in own.items():
        for stamp, candidates in others.get(role, {}).items():
            x = truth.get(stamp)
            if x is None or not x.effort or not x.velocity:
                continue
            for msg in [samples[role][stamp], *candidates]:
                if is_own(msg, x):
                    samples[role][stamp] = msg
                    break


@dataclass
class RecordedRun:
    bag: str
    trajectory: Trajectory
    values: dict                    # resolved parameters: defaults + the bag's run parameters
    run_params_found: bool          # False: values are defaults with N, rate, duration inferred
    case: str | None                # from the bag's custom_data, if the recorder was told
    info: BagInfo
    topics: dict[str, str]          # role -> bag topic
    streams: Streams = field(repr=False)

    @property
    def num_modes(self) -> int:
        return int(self.trajectory.modes.shape[1])

    def verdict(self) -> dict:
        """complete, healthy, partial, reasons and per-topic loss (see :func:`verdict`)."""
        return verdict(self.streams, last_s=float(self.trajectory.t[-1]), values=self.values,
                       run_params_found=self.run_params_found)


def _trajectory(bag_dir: str, s: Streams) -> Trajectory:
    for role in ('truth', 'reference', 'torque', 'controller_state'):
        if role not in s.topics:
            raise RunDataError(f'{bag_dir}: no {m.ROLES[role].name} topic in the bag '
                               f'(has: {", ".join(sorted(s.info.topics)) or "nothing"})')
    truth, ref = s.samples['truth'], s.samples['reference']
    torque, state = s.samples['torque'], s.samples['controller_state']
    t_x = sorted(set(truth) & set(ref))
    t_u = sorted(set(torque) & set(state))
    if not t_x or not t_u:
        raise RunDataError(f'{bag_dir}: no complete sample (truth {len(truth)}, reference '
                           f'{len(ref)}, torque {len(torque)}, controller state {len(state)})')
    first = truth[t_x[0]]
    N = len(first.name) - 3
    if N < 1 or list(first.name) != m.truth_names(N):
        raise RunDataError(f'{s.topics["truth"]}: joint names {list(first.name)} are not '
                           'pitch, p1..pN, tip, disturbance')
    X = np.array([truth[t].position[:N + 2] for t in t_x], dtype=float)
    V = np.array([[ref[t].vector.x, ref[t].vector.y, ref[t].vector.z] for t in t_x], dtype=float)
    u = np.array([torque[t].wrench.torque.z for t in t_u], dtype=float)
    S = np.array([state[t].position[:5] for t in t_u], dtype=float)
    return Trajectory(t=np.array(t_x, dtype=float) * 1e-9, psi=X[:, 0], v=V, tip=X[:, N + 1],
                      modes=X[:, 1:N + 1], t_u=np.array(t_u, dtype=float) * 1e-9, u=u, e=S[:, 0],
                      ky_hat=S[:, 1], U_hat=S[:, 2:5], delta_Lb=np.empty(0))   # set by load_run


def load_run(bag_dir) -> RecordedRun:
    """Read a recorded run. BagError (or its RunDataError) says what is missing or wrong."""
    bag_dir = str(bag_dir)
    s = read_streams(bag_dir)
    tr = _trajectory(bag_dir, s)
    N = tr.modes.shape[1]
    values, found = run_parameters(s.custom)
    if not found:   # what the streams tell
        values['num_modes'] = N
        if len(tr.t) > 1:
            values['rate_hz'] = 1.0 / float(np.median(np.diff(tr.t)))
        values['duration'] = float(tr.t[-1]) or values['duration']
    elif values['num_modes'] != N:
        raise RunDataError(f'{bag_dir}: run parameters say num_modes = {values["num_modes"]}, '
                           f'the truth stream has {N} modes')
    tr = replace(tr, delta_Lb=deflection_at_Lb(tr.modes, values))
    return RecordedRun(bag_dir, tr, values, found, s.custom.get(m.BAG_CASE) or None, s.info, s.topics, s)


def load(bag_dir) -> tuple[Trajectory, dict]:
    """(trajectory, resolved parameters) of the run recorded in ``bag_dir``."""
    run = load_run(bag_dir)
    return run.trajectory, run.values


def plant_status(diagnostics: list, namespace: str = '/') -> dict | None:
    return node_status(diagnostics, 'plant', namespace)


def node_status(diagnostics: list, node: str, namespace: str = '/') -> dict | None:
    """The last recorded status of ``node`` in ``namespace`` (interface.status_values)."""
    name = m.status_name(node, namespace)
    for msg, _ in reversed(diagnostics):
        for status in msg.status:
            if status.name == name:
                return m.status_values(status)
    return None


def namespace_of(s: 'Streams') -> str:
    """The namespace the run was recorded in, from its truth topic ('/sat1' for /sat1/flexsat/truth)."""
    truth = s.topics.get('truth') or m.TRUTH.name
    return '/' + truth.strip('/').removesuffix(m.TRUTH.name).strip('/')


def _yaml(custom: dict, key: str) -> dict:
    try:
        doc = yaml.safe_load(custom.get(key) or '')
    except yaml.YAMLError:
        return {}
    return doc if isinstance(doc, dict) else {}


def lossy_topics(custom: dict[str, str]) -> dict[str, dict]:
    """{topic: its loss counts} of each topic the recorder counted a lost message on (interface.BAG_LOSS)."""
    return {t: v for t, v in _yaml(custom, m.BAG_LOSS).items() if isinstance(v, dict) and (v.get('lost') or 0) > 0}


def verdict(s: Streams, *, last_s: float, values: dict, run_params_found: bool) -> dict:
    """Whether the bag holds the whole run, losslessly, of a plant that ended well.

    partial: a file unfinished, the recorder's own verdict partial, no final plant status saying done,
    or the recording ends (last sample at ``last_s``) before the run's duration. complete: not partial
    and no topic lost a message; 'unknown' when the bag has no loss counts (another recorder's, e.g.
    `ros2 bag record`). healthy, a fact of the run rather than of the recording: not partial, no loop
    node's last status unhealthy (level ERROR) and no foreign loop traffic in the bag. ``reasons`` says
    why not, one line each, and what was set aside.
    """
    reasons: list[str] = []
    partial = False
    if not s.info.complete:
        partial = True
        reasons.append('bag unfinished: the recorder did not close it (run `flexsat bag recover`)')
    recorder = _yaml(s.custom, m.BAG_RUN_STATUS)
    if recorder.get('partial'):
        partial = True
        reasons += [f'recorder: {r}' for r in recorder.get('reasons') or ['partial']]
    plant = plant_status(s.events['diagnostics'], namespace_of(s))
    if plant is None:
        partial = True
        reasons.append('no status of the plant recorded on /diagnostics')
    elif plant.get('done') is not True:
        partial = True
        reasons.append(f'plant did not finish: last status "{plant["message"]}" at sim time '
                       f'{plant.get("sim_time", "?")} s')
    if not s.events['run']:
        reasons.append(f'no run start on {m.RUN.name}')
    if run_params_found and last_s < values['duration'] - 0.5 / values['rate_hz']:
        partial = True
        reasons.append(f'the recording ends at t = {last_s:g} s of the run\'s {values["duration"]:g} s')
    loss = _yaml(s.custom, m.BAG_LOSS)
    lossy = lossy_topics(s.custom)
    reasons += [f'{t}: {v["lost"]} of {v.get("published", "?")} published messages not recorded'
                for t, v in sorted(lossy.items())]
    if not loss:
        reasons.append('no loss counts in the bag: completeness of the topics unknown')
    complete = False if partial or lossy else (True if loss else 'unknown')
    # Healthy: every loop node's last status says so (WARN, faults counted and rejected, is healthy).
    ns, unhealthy = namespace_of(s), []
    for node in m.LOOP_NODES:
        st = node_status(s.events['diagnostics'], node, ns)
        if st is not None and (st.get('healthy') is False or st.get('level', 0) >= 2):
            unhealthy.append(f'{node}: {st.get("reasons") or st.get("message")}')
    reasons += unhealthy
    for topic, why in sorted(s.set_aside.items()):
        counts = ', '.join(f'{r} {n}' for r, n in sorted(why.items()))
        reasons.append(f'{topic}: {sum(why.values())} message(s) the nodes reject set aside ({counts})')
    foreign = [f'{topic}: {n} sample(s) with a second, different message (foreign loop traffic)'
               for topic, n in sorted(s.conflicts.items())]
    reasons += foreign
    return {'complete': complete, 'healthy': not partial and not unhealthy and not foreign,
            'partial': partial, 'reasons': reasons, 'loss': loss, 'plant_status': plant,
            'set_aside': s.set_aside, 'foreign': foreign}
