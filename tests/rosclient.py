"""The test process's own rclpy node: subscriptions that collect, publishers, services, parameters.

One :class:`RosClient` owns an rclpy Context (so tests never share global rclpy state), one node and a
SingleThreadedExecutor spinning in a background thread. Callbacks only append to lists under a lock;
the test thread waits on conditions with :meth:`RosClient.wait_for` (deadline, never a fixed sleep).

Parameters go through the same rcl_interfaces services ``ros2 param`` uses: /<node>/list_parameters,
get_parameters, set_parameters, describe_parameters, get_parameter_types.

Also here: :class:`Loop` (reference + controller processes and our inboxes, then plant runs against them),
:func:`compare_with_simulate` (a lockstep run against flexsat_ros.model.loop.simulate), and
:class:`Responder` (the test playing the controller for a plant).

The ``ros`` fixture (import it into a test module) gives a started client and closes it at teardown.
"""
from __future__ import annotations

import os
import threading
import time
from typing import Any, Callable

import numpy as np
import pytest
import rclpy
import yaml
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile

from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import (DescribeParameters, GetParameters, GetParameterTypes, ListParameters,
                                SetParameters)

from flexsat_ros import interface as m
from flexsat_ros.nodes.qos import LOOP_QOS
from flexsat_ros import params
from flexsat_ros.model.loop import simulate
from nominal import num_samples

DEFAULT_TIMEOUT = 30.0     # s: generous, the machine is shared

# Our subscriptions: the loop topics' reliability and durability, but a deeper reader history than the
# nodes' writers (LOOP_QOS): a Python executor that falls behind a lockstep run (several hundred
# messages a second on three topics) must not see the oldest samples overwritten in its reader queue.
COLLECT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=20000,
                         reliability=LOOP_QOS.reliability, durability=LOOP_QOS.durability)


class Inbox:
    """Messages of one subscription, in arrival order."""

    def __init__(self, client: 'RosClient', topic: str):
        self.client = client
        self.topic = topic
        self.msgs: list = []
        self.sub = None

    def _on_msg(self, msg) -> None:
        with self.client._cond:
            self.msgs.append(msg)
            self.client._cond.notify_all()

    def snapshot(self) -> list:
        with self.client._cond:
            return list(self.msgs)

    def clear(self) -> None:
        with self.client._cond:
            self.msgs.clear()

    def __len__(self) -> int:
        with self.client._cond:
            return len(self.msgs)

    def by_stamp(self, keep=None) -> dict[int, Any]:
        """The first message of each header stamp (integer ns), of those ``keep(msg)`` accepts if given."""
        out: dict[int, Any] = {}
        for msg in self.snapshot():
            if keep is None or keep(msg):
                out.setdefault(m.to_ns(msg.header.stamp), msg)
        return out

    def wait_stamp(self, t_ns: int, timeout: float = DEFAULT_TIMEOUT):
        """The first message stamped ``t_ns`` (waits for it)."""
        found: list = []

        def pred():
            for msg in self.msgs:
                if m.to_ns(msg.header.stamp) == t_ns:
                    found.append(msg)
                    return True
            return False
        self.client.wait_for(pred, timeout, f'{self.topic} stamped {t_ns} ns')
        return found[0]


class RosClient:
    def __init__(self, name: str = 'flexsat_test'):
        self.context = Context()
        rclpy.init(context=self.context, args=[])
        self.node = rclpy.create_node(name, context=self.context, enable_rosout=False,
                                      start_parameter_services=False)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._spin, name=f'{name}-spin', daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            while self.context.ok():
                self.executor.spin_once(timeout_sec=0.05)
        except (ExternalShutdownException, rclpy.executors.ShutdownException):
            pass
        except Exception:  # context torn down under us at close
            if self.context.ok():
                raise

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=2.0)
        rclpy.try_shutdown(context=self.context)
        self._thread.join(5.0)
        self.node.destroy_node()

    # --- waiting -----------------------------------------------------------------------------------
    def wait_for(self, predicate: Callable[[], bool], timeout: float = DEFAULT_TIMEOUT,
                 what='condition', poll: float = 0.02) -> None:
        """Wait until ``predicate()`` (evaluated under the inbox lock) holds; AssertionError on timeout.

        Re-evaluated on every message and at least every ``poll`` s (for graph conditions).
        """
        deadline = time.monotonic() + timeout
        with self._cond:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    text = what() if callable(what) else what
                    raise AssertionError(f'timed out after {timeout:g} s waiting for {text}')
                self._cond.wait(min(left, poll))

    # --- topics ------------------------------------------------------------------------------------
    def subscribe(self, msg_type, topic: str, qos=COLLECT_QOS) -> Inbox:
        inbox = Inbox(self, topic)
        inbox.sub = self.node.create_subscription(msg_type, topic, inbox._on_msg, qos)
        return inbox

    def publisher(self, msg_type, topic: str, qos=LOOP_QOS):
        return self.node.create_publisher(msg_type, topic, qos)

    def wait_matched(self, endpoint, count: int = 1, timeout: float = DEFAULT_TIMEOUT) -> None:
        """Until a publisher has ``count`` matched subscriptions (or a subscription publishers)."""
        get = (endpoint.get_subscription_count if hasattr(endpoint, 'get_subscription_count')
               else endpoint.get_publisher_count)
        self.wait_for(lambda: get() >= count, timeout, f'{count} match(es) on {endpoint.topic_name}')

    # --- services ----------------------------------------------------------------------------------
    def call(self, srv_type, name: str, request, timeout: float = DEFAULT_TIMEOUT):
        client = self.node.create_client(srv_type, name)
        try:
            if not client.wait_for_service(timeout_sec=timeout):
                raise AssertionError(f'service {name} not available within {timeout:g} s')
            future = client.call_async(request)
            done = threading.Event()
            future.add_done_callback(lambda _f: done.set())
            if not done.wait(timeout):
                raise AssertionError(f'service {name}: no response within {timeout:g} s')
            return future.result()
        finally:
            self.node.destroy_client(client)

    # --- parameters (what `ros2 param` does) -------------------------------------------------------
    def list_parameters(self, node: str) -> list[str]:
        resp = self.call(ListParameters, f'/{node}/list_parameters', ListParameters.Request())
        return list(resp.result.names)

    def get_parameters(self, node: str, names: list[str]) -> dict[str, Any]:
        resp = self.call(GetParameters, f'/{node}/get_parameters', GetParameters.Request(names=names))
        return {n: parameter_value(v) for n, v in zip(names, resp.values)}

    def get(self, node: str, name: str) -> Any:
        return self.get_parameters(node, [name])[name]

    def get_parameter_types(self, node: str, names: list[str]) -> dict[str, int]:
        resp = self.call(GetParameterTypes, f'/{node}/get_parameter_types',
                         GetParameterTypes.Request(names=names))
        return dict(zip(names, resp.types))

    def describe_parameters(self, node: str, names: list[str]) -> dict:
        resp = self.call(DescribeParameters, f'/{node}/describe_parameters',
                         DescribeParameters.Request(names=names))
        return {d.name: d for d in resp.descriptors}

    def set_parameters(self, node: str, values: dict[str, Any]) -> dict:
        """One set_parameters request, each value its own Parameter (typed as Python types it, or a
        ready rcl_interfaces ParameterValue); returns {name: SetParametersResult}."""
        req = SetParameters.Request()
        for name, value in values.items():
            if isinstance(value, ParameterValue):
                req.parameters.append(ParameterMsg(name=name, value=value))
            else:
                req.parameters.append(Parameter(name, value=value).to_parameter_msg())
        resp = self.call(SetParameters, f'/{node}/set_parameters', req)
        return dict(zip(values, resp.results))

    def set(self, node: str, name: str, value: Any):
        return self.set_parameters(node, {name: value})[name]


def parameter_value(v) -> Any:
    """rcl_interfaces/ParameterValue to a plain Python value (None when not set)."""
    t = v.type
    if t == ParameterType.PARAMETER_NOT_SET:
        return None
    if t == ParameterType.PARAMETER_BOOL:
        return v.bool_value
    if t == ParameterType.PARAMETER_INTEGER:
        return v.integer_value
    if t == ParameterType.PARAMETER_DOUBLE:
        return v.double_value
    if t == ParameterType.PARAMETER_STRING:
        return v.string_value
    if t == ParameterType.PARAMETER_DOUBLE_ARRAY:
        return [float(x) for x in v.double_array_value]
    if t == ParameterType.PARAMETER_INTEGER_ARRAY:
        return [int(x) for x in v.integer_array_value]
    if t == ParameterType.PARAMETER_BOOL_ARRAY:
        return list(v.bool_array_value)
    if t == ParameterType.PARAMETER_STRING_ARRAY:
        return list(v.string_array_value)
    return bytes(v.byte_array_value)


# --- node processes --------------------------------------------------------------------------------
def wait_node_ready(ros: RosClient, proc, node: str, timeout: float = DEFAULT_TIMEOUT) -> None:
    """Until ``node``'s parameter services answer (declared parameters, callbacks installed).

    Fails at once, with the node's output, if the process exits first.
    """
    deadline = time.monotonic() + timeout
    client = ros.node.create_client(ListParameters, f'/{node}/list_parameters')
    try:
        while not client.wait_for_service(timeout_sec=0.1):
            if not proc.running:
                raise AssertionError(f'{node} exited ({proc.returncode}):\n{proc.output()[-3000:]}')
            if time.monotonic() > deadline:
                raise AssertionError(f'{node} not up within {timeout:g} s:\n{proc.output()[-3000:]}')
    finally:
        ros.node.destroy_client(client)


def wait_exit(proc, timeout: float) -> int:
    """The process's exit status; AssertionError with its output if it runs past ``timeout``."""
    deadline = time.monotonic() + timeout
    while proc.running:
        if time.monotonic() > deadline:
            raise AssertionError(f'{proc.name} still running after {timeout:g} s:\n'
                                 f'{proc.output()[-3000:]}')
        time.sleep(0.05)
    return proc.returncode


def diagnostics_inbox(ros: 'RosClient') -> Inbox:
    from diagnostic_msgs.msg import DiagnosticArray
    return ros.subscribe(DiagnosticArray, m.DIAGNOSTICS.name)


def node_status(ros: 'RosClient', inbox: Inbox, node: str = 'plant', ns: str | None = None,
                until=lambda st: st.get('done') or st.get('reasons'), timeout: float = DEFAULT_TIMEOUT) -> dict:
    """The last /diagnostics status of ``node`` (interface.status_values), once ``until(status)`` holds."""
    name = m.status_name(node, ns or '/')
    found = {}

    def pred():
        for msg in inbox.snapshot():
            for st in msg.status:
                if st.name == name:
                    found['status'] = m.status_values(st)
        return 'status' in found and until(found['status'])
    ros.wait_for(pred, timeout, lambda: f'final status of {name} (last: {found.get("status")})')
    return found['status']


def rel_dev(a, b) -> float:
    """max |a - b| over a series, relative to the largest |b| of that series."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    scale = max(float(np.max(np.abs(b))), 1e-300)
    return float(np.max(np.abs(a - b))) / scale


@pytest.fixture
def ros():
    client = RosClient()
    try:
        yield client
    finally:
        client.close()


# --- run setup -------------------------------------------------------------------------------------
def write_params(path, values: dict) -> str:
    """One params file every node reads: all values under '/**' (matches any namespace).

    A node-name key ('plant:') only matches the node in the root namespace, so namespaced test runs
    need this; each node picks its own names from the table and ignores the rest.
    """
    body = {p.name: values[p.name] for p in params.TABLE if p.node in params.RUN_NODES}
    with open(path, 'w') as f:
        yaml.safe_dump({'/**': {'ros__parameters': body}}, f, sort_keys=False)
    return str(path)


def node_args(params_file: str, *assignments: str, ns: str | None = None) -> list[str]:
    """--ros-args for one node; ``ns`` puts it (topics, services and /clock) in a namespace of its own."""
    args = ['--ros-args', '--params-file', str(params_file)]
    for a in assignments:
        args += ['-p', a]
    if ns:
        args += ['-r', f'__ns:={ns}', '-r', f'/clock:={ns}/clock']
    return args


def topic(name: str, ns: str | None = None) -> str:
    return f'{ns}/{name.lstrip("/")}' if ns else name


# A process sending argv[1] JointStates to topic argv[2] as fast as it can, from a publisher that keeps one,
# once argv[3] subscriptions (default 1) have matched: a later one would miss the start unseen (volatile).
FLOOD = '''
import sys, time, rclpy
from rclpy.duration import Duration
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from flexsat_ros.nodes.fastdds import use_fastdds_profile
use_fastdds_profile(heartbeat_period=0.01)   # the final heartbeats tell the reader what is gone
rclpy.init()
node = rclpy.create_node('flood')
pub = node.create_publisher(JointState, sys.argv[2],
                            QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))
while pub.get_subscription_count() < (int(sys.argv[3]) if len(sys.argv) > 3 else 1):
    time.sleep(0.01)
msg = JointState(name=['a'] * 8, position=[0.1] * 8, velocity=[0.1] * 8, effort=[0.1] * 8)
for i in range(int(sys.argv[1])):
    msg.header.stamp.nanosec = i
    pub.publish(msg)
    if i == 0:   # a stream's leading gap reads as sent before we subscribed: sample 1 must arrive
        pub.wait_for_all_acked(Duration(seconds=10))
pub.wait_for_all_acked(Duration(seconds=10))
'''


class Loop:
    """Reference and controller processes (optionally in a namespace) and our inboxes on the loop topics."""

    def __init__(self, procs, ros: RosClient, params_file: str, ns: str | None = None):
        from geometry_msgs.msg import WrenchStamped
        from sensor_msgs.msg import JointState
        self.procs, self.ros, self.params_file, self.ns = procs, ros, params_file, ns
        # Measurement last: our endpoints reach a new plant in creation order, so once it counts our
        # measurement subscription (and starts) it knows the others too.
        self.truth = ros.subscribe(JointState, topic(m.TRUTH.name, ns))
        self.torque = ros.subscribe(WrenchStamped, topic(m.TORQUE.name, ns))
        self.state = ros.subscribe(JointState, topic(m.CONTROLLER_STATE.name, ns))
        self.diag = diagnostics_inbox(ros)
        self.meas = ros.subscribe(JointState, topic(m.MEASUREMENT.name, ns))
        self.reference = procs.start_node('reference', node_args(params_file, ns=ns))
        self.controller = procs.start_node('controller', node_args(params_file, ns=ns))
        self.wait_ready(self.reference, 'reference')
        self.wait_ready(self.controller, 'controller')

    def wait_ready(self, proc, node: str) -> None:
        wait_node_ready(self.ros, proc, f'{self.ns or ""}/{node}'.lstrip('/'))

    def clear(self) -> None:
        for inbox in (self.meas, self.torque, self.truth, self.state):
            inbox.clear()

    def start_plant(self, values: dict, name: str, *assignments: str):
        """Start a plant for ``values`` (its own params file), waiting for the controller and us."""
        pfile = write_params(os.path.join(os.path.dirname(self.params_file), f'{name}.yaml'), values)
        # Our torque subscription matched to the controller: every torque will reach us.
        self.ros.wait_matched(self.torque.sub)
        return self.procs.start_node('plant', node_args(pfile, 'min_subscribers:=2', *assignments,
                                                        ns=self.ns), name=name)

    def fly(self, values: dict, name: str = 'plant', *assignments: str, timeout: float | None = None,
            all_torques: bool = True, exit_status: int = 0) -> dict:
        """One plant run to its end (the plant exiting with ``exit_status``): the collected streams and
        the plant's final status.

        Waits until we hold the truth of every sample and (``all_torques``) a torque for each.
        """
        K = num_samples(values)
        t0 = time.monotonic()
        plant = self.start_plant(values, name, *assignments)
        rc = wait_exit(plant, timeout or 30.0 + 0.02 * K)
        wall = time.monotonic() - t0
        assert rc == exit_status, plant.output()[-3000:]
        status = node_status(self.ros, self.diag, 'plant', self.ns)
        # The plant waits for its last messages to be acknowledged before it exits, so they are here;
        # the wait only covers our executor not having run the callbacks yet.
        self.ros.wait_for(
            lambda: (len(self.truth.by_stamp()) >= K + 1
                     and len(self.torque.by_stamp()) >= (K if all_torques else 0)), 10.0,
            lambda: f'{K + 1} truth and {K} torque samples (have {len(self.truth.by_stamp())}, '
                    f'{len(self.torque.by_stamp())})')
        return dict(meas=self.meas, torque=self.torque, truth=self.truth, status=status, wall=wall,
                    K=K, plant=plant)


def run_lockstep(procs, ros: RosClient, tmp_path, values: dict, ns: str | None = None) -> dict:
    """Reference, controller and plant for ``values``, one run."""
    loop = Loop(procs, ros, write_params(tmp_path / 'loop.yaml', values), ns)
    return loop.fly(values)


def compare_with_simulate(run: dict, values: dict, rel_tol: float = 1e-9, label: str = 'lockstep',
                          faults_ok: bool = False, ours=None) -> dict:
    """Deviations of a run (from :meth:`Loop.fly`) from simulate(values), per series relative to the
    series' largest value; asserts each is at most ``rel_tol``. ``ours(msg)``: a torque the test itself
    published (a rogue's), not the controller's.

    A plain lockstep run repeats simulate()'s arithmetic (only the tip is summed in another order), so it
    is within a few ulps; the default 1e-9 also holds runs that do not repeat it step for step (a restarted
    reference recomputes v), whose round-off the loop amplifies ~2e4-fold (tolerance.loop_cond)."""
    ref = simulate(values)
    K, N = run['K'], ref.num_modes
    T = round(1e9 / values['rate_hz'])
    status = run['status']
    assert status['cycles'] == K and status['done'] is True, status
    assert status['timeouts'] == 0 and (faults_ok or not any(k.startswith('fault.') for k in status)), status

    # A rogue's torque (tests/test_fault_injection.py) may reach us before the controller's.
    torques = run['torque'].by_stamp(keep=lambda msg: not (ours and ours(msg)))
    assert sorted(torques) == [k * T for k in range(K)], 'torque stamps are not t_0..t_(K-1)'
    u_ros = np.array([torques[k * T].wrench.torque.z for k in range(K)])

    truth = run['truth'].by_stamp()
    assert sorted(truth) == [k * T for k in range(K + 1)], 'truth stamps are not t_0..t_K'
    t_ns, X_ros, u_truth, tip_ros = truth_arrays([truth[k * T] for k in range(K + 1)], N)

    dev = dict(u=rel_dev(u_ros, ref.u), u_applied=rel_dev(u_truth[:K], ref.u),
               tip=rel_dev(tip_ros, ref.tip))
    # Each state component against its own scale (psi starts at 0, the modes are tiny).
    cols = {'psi': [0], 'p': list(range(1, N + 1)), 'psi_dot': [N + 1],
            'p_dot': list(range(N + 2, 2 * N + 2)), 'd': [2 * N + 2]}
    for key, idx in cols.items():
        if key == 'd' and not values['disturbance_enabled']:
            assert np.all(X_ros[:, idx] == 0.0) and np.all(ref.X[:, idx] == 0.0)
            continue
        dev[key] = max(rel_dev(X_ros[:, i], ref.X[:, i]) for i in idx)
    print(f'\n{label} N={N} disturbance={values["disturbance_enabled"]}: {K} cycles in '
          f'{run["wall"]:.2f} s wall (plant real-time factor {status["real_time_factor"]}), '
          f'resends {status["resends"]}; max relative deviation ' +
          ', '.join(f'{k} {v:.2e}' for k, v in dev.items()))
    bad = {k: v for k, v in dev.items() if not v <= rel_tol}
    assert not bad, f'ROS run differs from simulate(): {bad}'
    # The run actually did something (a zero loop would match trivially).
    assert np.max(np.abs(ref.u)) > 1.0 and np.max(np.abs(ref.X[:, 0])) > 1e-4
    return dev


def truth_arrays(msgs: list, num_modes: int):
    """Truth messages (one per stamp, in stamp order) as (t_ns, X rows like LoopResult.X, u, tip)."""
    N = num_modes
    t, X, u, tip = [], [], [], []
    for msg in msgs:
        pos, vel, eff = list(msg.position), list(msg.velocity), list(msg.effort)
        assert list(msg.name) == m.truth_names(N), msg.name
        t.append(m.to_ns(msg.header.stamp))
        X.append([*pos[:N + 1], *vel[:N + 1], eff[-1]])
        u.append(eff[0])
        tip.append(pos[N + 1])
    return np.array(t), np.array(X), np.array(u), np.array(tip)


class Responder:
    """The test playing the controller for a plant: answers each measurement stamped t_k with
    ``torque(k)`` (a float, or None: do not answer), stamped t_k, from the executor thread.

    A resent sample gets the same answer again, as the controller node does.
    """

    def __init__(self, ros: RosClient, period_ns: int, torque: Callable[[int], float | None],
                 ns: str | None = None):
        from geometry_msgs.msg import WrenchStamped
        from sensor_msgs.msg import JointState
        self.ros, self.T, self.torque = ros, period_ns, torque
        self.pub = ros.node.create_publisher(WrenchStamped, topic(m.TORQUE.name, ns), LOOP_QOS)
        self.seen: list[int] = []        # samples received (resends included)
        self.answered: list[int] = []
        self._msg = WrenchStamped()
        self._msg.header.frame_id = m.BODY_FRAME
        self.sub = ros.node.create_subscription(JointState, topic(m.MEASUREMENT.name, ns), self._on_meas,
                                                COLLECT_QOS)

    def _on_meas(self, meas) -> None:
        t = m.to_ns(meas.header.stamp)
        k, rem = divmod(t, self.T)
        assert rem == 0, t
        with self.ros._cond:
            self.seen.append(k)
            self.ros._cond.notify_all()
        u = self.torque(k)
        if u is None:
            return
        m.set_stamp(self._msg.header.stamp, t)
        self._msg.wrench.torque.z = float(u)
        self.pub.publish(self._msg)
        with self.ros._cond:
            self.answered.append(k)
            self.ros._cond.notify_all()
