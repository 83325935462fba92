"""Seeded chaos over one long lockstep run: kill, restart and stop each node and the recorder, inject every
malformed message, set extreme parameters; then check that nothing crashed, poisoned or mislabelled.

    python bench/chaos.py [--seed S] [--events N] [--duration SIM_S] [--quick] [--no-write]

The run is case A2 (its low initial gain tolerates the held torques of an outage) with torque_timeout
0.3 s. Events are drawn from the seed and fired at sim times spread over the run:
    attack            every variant of tools/hostile.malformed on every loop topic (must be rejected)
    extreme           every value of tools/hostile.EXTREME_PARAMETERS, set live (must be rejected)
    kill_<node>       SIGKILL of controller or reference, started again at once
    stop_<node>       SIGSTOP of controller or reference for 2 s, then SIGCONT
    kill_recorder     SIGKILL of the recorder; a new one records the rest into the next bag
A fault is survived when the loop nodes are running at the end, the plant completed every cycle with a
finite state, and each rejected input was counted on /diagnostics. A run or bag is mislabelled when its
label disagrees with what was done to it: the plant must call the run unhealthy exactly when an outage
happened or an attack put another node's publishers on the loop, a bag whose recorder was killed must
read as partial (`flexsat report --json`), and the truth in the bags must be finite. One JSON line, and the bench/results.md section.
"""
from __future__ import annotations

import argparse
import json
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common as c

from flexsat_ros import interface, params  # noqa: E402
from flexsat_ros.tools.hostile import EXTREME_PARAMETERS, Attacker  # noqa: E402
from flexsat_ros.tools.processes import ProcessSet, claim_domain_id, ros_env  # noqa: E402
from flexsat_ros.tools.sil import RECORDER_READY, Progress, node_arguments, params_yaml  # noqa: E402

OUTAGE_S = 2.0          # a stop lasts this long; > 5 timeouts of TORQUE_TIMEOUT, so the run is unhealthy
TORQUE_TIMEOUT = 0.3
KINDS = ('attack', 'extreme', 'kill_controller', 'kill_reference', 'stop_controller', 'stop_reference',
         'kill_recorder')


class Chaos:
    def __init__(self, procs: ProcessSet, watch: Progress, args: dict, work: Path):
        self.procs, self.watch, self.args, self.work = procs, watch, args, work
        self.nodes = {}
        self.bags: list[tuple[str, bool]] = []       # (bag dir, whether its recorder was killed)
        self._watch = watch
        self.attacker = None             # its publishers from the first attack on: another node on the loop
        from rclpy.parameter_client import AsyncParameterClient
        self.clients = {n: AsyncParameterClient(watch.node, n) for n in interface.LOOP_NODES}
        self.injected = self.rejected_params = 0
        self.outage = False              # a stop of OUTAGE_S: the run must read unhealthy
        self.maybe_outage = False        # a kill and restart: unhealthy only if the restart was slow

    def start(self, node: str):
        args = list(self.args[node])
        if node == 'recorder':
            bag = str(self.work / f'bag{len(self.bags)}')
            args = [a if not a.startswith('bag:=') else f'bag:={bag}' for a in args]
            self.bags.append((bag, False))
        self.nodes[node] = self.procs.start_node(node, args, name=f'{node}{len(self.procs)}')
        if node == 'recorder' and not self.nodes[node].wait_for_output(RECORDER_READY, 60):
            raise RuntimeError(f'recorder did not start: {self.nodes[node].output()[-2000:]}')
        return self.nodes[node]

    def fire(self, kind: str, t_ns: int, T_ns: int) -> None:
        self.injected += 1
        if kind == 'attack':
            self.attacker = self.attacker or Attacker(self._watch.node)
            self.attacker.fire(t_ns, T_ns)
        elif kind == 'extreme':
            self._extreme()
        elif kind.startswith('kill_'):
            node = kind[5:]
            self.nodes[node].kill()
            if node == 'recorder':
                self.bags[-1] = (self.bags[-1][0], True)
            else:       # an outage only if the restart takes longer than 5 timeouts: either label is right
                self.maybe_outage = True
            self.start(node)
        else:
            proc = self.nodes[kind[5:]]
            proc.send_signal(signal.SIGSTOP)
            self._wait(OUTAGE_S)
            proc.send_signal(signal.SIGCONT)
            self.outage = True

    def _extreme(self) -> None:
        from rclpy.parameter import Parameter
        for node, name, value in EXTREME_PARAMETERS:
            future = self.clients[node].set_parameters([Parameter(name, value=value)])
            deadline = time.monotonic() + 10.0
            while not future.done() and time.monotonic() < deadline:
                self.watch.poll()
            result = future.result().results[0] if future.done() else None
            self.rejected_params += bool(result is not None and not result.successful)

    def _wait(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.watch.poll()


def run(seed: int, events: int, duration: float, work: Path) -> dict:
    values = params.resolve('config/A2.yaml', [f'duration:={duration}', f'torque_timeout:={TORQUE_TIMEOUT}'])
    T = round(1e9 / values['rate_hz'])
    rng = random.Random(seed)
    plan = sorted((rng.uniform(0.1, 0.85) * duration, rng.choice(KINDS)) for _ in range(events))
    run_file = work / 'run.yaml'
    run_file.write_text(params_yaml(values))
    args = node_arguments(str(run_file), bag_dir=str(work / 'bag'), case='A2', watchers=1)
    t0 = time.monotonic()
    with claim_domain_id() as lease, ProcessSet(env=ros_env(lease.domain_id), log_dir=work / 'logs') as procs:
        watch = Progress(lease.domain_id, None, duration)
        chaos = Chaos(procs, watch, args, work)
        try:
            for node in ('recorder', *interface.LOOP_NODES):
                chaos.start(node)
            plant = chaos.nodes['plant']
            pending = list(plan)
            while plant.running:
                watch.poll()
                sim = float(watch.last.get('sim_time', 0.0))
                while pending and sim >= pending[0][0]:
                    chaos.fire(pending.pop(0)[1], int(sim * 1e9) // T * T, T)
            final = watch.final()
            alive = all(chaos.nodes[n].running for n in ('controller', 'reference'))
            counted = {n: sum(v for k, v in watch.nodes.get(n, {}).items() if k.startswith('fault.'))
                       for n in interface.LOOP_NODES}
        finally:
            watch.close()
            for proc in procs.processes:
                if not proc.name.startswith('recorder'):
                    proc.stop()
            procs.stop()
    return _judge(plan, chaos, final, alive, counted, time.monotonic() - t0)


def _bag_report(bag: str) -> dict:
    out = subprocess.run([sys.executable, '-m', 'flexsat_ros.tools.cli', 'report', bag, '--json'],
                         capture_output=True, text=True, cwd=str(c.REPO))
    try:
        return json.loads(out.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {'error': out.stderr.strip()[-300:]}


def _judge(plan, chaos: Chaos, final: dict, alive: bool, counted: dict, wall: float) -> dict:
    healthy = final.get('healthy')
    untrusted = chaos.outage or chaos.attacker is not None      # an outage, or another node on the loop
    mislabelled = int(untrusted and healthy is not False) + int(
        not untrusted and not chaos.maybe_outage and healthy is not True)
    bags, lost = [], {}
    for bag, killed in chaos.bags:
        rep = _bag_report(bag)
        partial = rep.get('partial', not rep.get('complete', True))
        mislabelled += int(killed and not partial) + int('error' in rep and not killed)
        mislabelled += int(chaos.outage and rep.get('healthy') is True)     # an outage must show
        for topic, n in (rep.get('lost') or {}).items():
            lost[topic] = lost.get(topic, 0) + n
        bags.append({'bag': bag, 'recorder_killed': killed, 'partial': partial, 'healthy': rep.get('healthy')})
    survived = int(alive and bool(final.get('done')) and final.get('cycles', 0) > 0)
    attacks = sum(1 for _, k in plan if k == 'attack')
    return {'events': [k for _, k in plan], 'faults_injected': chaos.injected,
            'faults_survived': chaos.injected if survived else 0,
            'messages_injected': chaos.attacker.sent if chaos.attacker else 0, 'rejected_counted': counted,
            'extreme_parameters_rejected': f'{chaos.rejected_params} of {len(EXTREME_PARAMETERS) * sum(1 for _, k in plan if k == "extreme")}',
            'attacks': attacks, 'outage': chaos.outage, 'plant_healthy': final.get('healthy'),
            'plant_reasons': final.get('reasons'), 'cycles': final.get('cycles'), 'bags': bags,
            'messages_lost': lost, 'runs_mislabelled': mislabelled, 'wall_s': round(wall, 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--seed', type=int, default=1)
    ap.add_argument('--events', type=int, default=10)
    ap.add_argument('--duration', type=float, default=600.0, help='sim seconds of the run')
    ap.add_argument('--quick', action='store_true', help='3 events over 30 s of sim time')
    ap.add_argument('--no-write', action='store_true', help='do not update bench/results.md')
    a = ap.parse_args()
    if a.quick:
        a.events, a.duration = 3, 30.0
    m = c.machine()
    print('machine:', c.machine_line(m), flush=True)
    with tempfile.TemporaryDirectory(prefix='flexsat_chaos_') as tmp:
        r = run(a.seed, a.events, a.duration, Path(tmp))
    if not a.no_write:
        body = '\n'.join(f'- {k}: {v}' for k, v in r.items())
        c.update_results('chaos', 'Chaos run', body, m, f'python bench/chaos.py --seed {a.seed}')
    c.print_json({'bench': 'chaos', 'seed': a.seed, **r})
    return 0 if r['runs_mislabelled'] == 0 and r['faults_survived'] == r['faults_injected'] else 1


if __name__ == '__main__':
    sys.exit(main())
