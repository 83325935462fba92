#!/usr/bin/env python3
"""Offline simulator: real-time factor of simulate() at N = 5, 20, 50 against the pinned baseline and
Basilisk in the same command, and the exponential integrator against scipy's LSODA at the same accuracy.

1. simulate(values) of case A1 (200 s at 100 Hz) with num_modes = N, repeated, in this process: wall time
   (median, set-up included), real-time factor = sim seconds / wall seconds, the set-up (PlantModel) time,
   and the cost of N = 50 relative to N = 5. The same for the pinned baseline (_common.BASELINE, the numpy
   code before the one engine) in a subprocess of this command: speed-up = its wall / ours.
   Basilisk anchor (bench/basilisk_hinged.py, if Basilisk is installed): hub + 2 hinged panels, RK4 at the
   same rate and duration; ratio = its wall / ours at N = 5.
   Realtime plant step: PlantModel.update_binned of a period with one torque arriving in it (two intervals,
   as the realtime plant node integrates it) at N = 5, p50 / p99 over 20,000 periods; the baseline's too.
2. Accuracy: the loop's torques u_k (piecewise constant over each period) are replayed open loop through
   (a) PlantIntegrator.advance (what the loop uses), (b) solve_ivp(LSODA) on the full rhs
   Spacecraft.rhs, one call per period with u_k held, at a ladder of tolerances, against (c) a tight
   Radau reference (rtol 1e-11, atol 1e-13). Errors are the largest over the samples of |psi - psi_ref|
   and |tip - tip_ref|. LSODA's figure is the loosest tolerance whose errors are both no larger than
   ours; its time is compared with ours over the same horizon (the first ``--horizon`` seconds).

    python bench/sim_offline.py                # N = 5, 20, 50 x 5 repeats; LSODA on the first 10 s
    python bench/sim_offline.py --quick        # tiny case (the test)

Targets: at N = 5 >= 10x the baseline and >= 10x Basilisk; N = 50 costs <= 10x N = 5; absolute (this
2-core machine) >= 3000x real time at N = 5; realtime plant step p99 <= 50 us at N = 5. Prints a table, updates bench/results.md (unless --no-write)
and ends with one JSON line.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as c  # noqa: E402

import numpy as np  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

from flexsat_ros import params  # noqa: E402
from flexsat_ros.model.config import plant_config  # noqa: E402
from flexsat_ros.model.loop import simulate  # noqa: E402
from flexsat_ros.model.plant import PlantModel

TARGET_RTF_N5 = 3000.0
TARGET_COST_N50_OVER_N5 = 10.0
TARGET_SPEEDUP = 10.0           # over the baseline, and over Basilisk
TARGET_STEP_P99_US = 50.0
# PlantModel.update_binned over PERIODS periods with a torque arriving 40 % into each (HOLD_BINS = 10).
STEP_CODE = '''
import json, time
import numpy as np
from flexsat_ros import params
from flexsat_ros.model.config import plant_config
try:
    from flexsat_ros.model.plant import PlantModel
except ImportError:                 # the baseline kept it in loop.py
    from flexsat_ros.model.loop import PlantModel
plant = PlantModel(plant_config(params.resolve(%(params_file)r, ['num_modes:=5'])))
for r in range(1, 10):
    plant.binned(r, 10)
bins, ns = [0.0] * 4 + [0.5] * 6, []
for k in range(%(periods)d):
    if k %% 1000 == 0:
        plant.reset()
    t0 = time.perf_counter_ns()
    plant.update_binned(plant.t_ns, bins)
    ns.append(time.perf_counter_ns() - t0)
us = np.array(ns[100:]) / 1e3
print(json.dumps({'p50_us': float(np.percentile(us, 50)), 'p99_us': float(np.percentile(us, 99))}))
'''
BASELINE_CODE = '''
import json, statistics, time
from flexsat_ros import params
from flexsat_ros.model.loop import simulate
out = {}
for N in %(modes)r:
    v = params.resolve(%(params_file)r, ['duration:=%(duration)r', f'num_modes:={N}'])
    simulate(dict(v, duration=1.0))
    walls = []
    for _ in range(%(repeat)d):
        t0 = time.perf_counter()
        simulate(v)
        walls.append(time.perf_counter() - t0)
    out[N] = statistics.median(walls)
print(json.dumps(out))
'''


def basilisk(duration: float, rate: float, repeat: int) -> dict | None:
    """bench/basilisk_hinged.py's JSON, or None (with the reason printed) where Basilisk is missing. Its
    cheapest run (a constant torque: dynamics alone, no control module) is the anchor."""
    out = subprocess.run([sys.executable, str(c.BENCH_DIR / 'basilisk_hinged.py'), '--torque', 'const', '--duration',
                          str(duration), '--rate', str(rate), '--repeat', str(repeat)], capture_output=True, text=True,
                         timeout=1800)
    if out.returncode:
        print(f'Basilisk anchor skipped: {out.stderr.strip().splitlines()[-1:] or out.returncode}', flush=True)
        return None
    return json.loads(out.stdout.strip().splitlines()[-1])
LSODA_RTOLS = tuple(10.0 ** (-k / 2) for k in range(8, 23))   # 1e-4, 3.2e-5, ... 1e-11


def time_simulate(values: dict, repeat: int) -> dict:
    simulate(dict(values, duration=1.0))            # warm caches and imports
    walls, cpus, setups = [], [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        PlantModel(plant_config(values))
        setups.append(time.perf_counter() - t0)
        t0, c0 = time.perf_counter(), time.process_time()
        simulate(values)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    wall = statistics.median(walls)
    return {'wall_s': wall, 'wall_min_s': min(walls), 'cpu_s': statistics.median(cpus),
            'rtf': values['duration'] / wall, 'rtf_best': values['duration'] / min(walls),
            'setup_ms': 1e3 * statistics.median(setups),
            'us_per_step': 1e6 * wall / round(values['duration'] * values['rate_hz'])}


def _per_period(sc, x0, torques, T, method, rtol, atol):
    """Integrate rhs period by period with each torque held; states at the period ends."""
    x = np.array(x0, dtype=float)
    out = np.empty((len(torques), x.size))
    for k, u in enumerate(torques):
        sol = solve_ivp(lambda t, z, u=u: sc.rhs(z, u), (0.0, T), x, method=method, rtol=rtol, atol=atol)
        if not sol.success:
            raise RuntimeError(f'{method} failed at period {k}: {sol.message}')
        x = sol.y[:, -1]
        out[k] = x
    return out


def accuracy(values: dict, horizon: float, rtols) -> dict:
    """Errors and times over the first ``horizon`` seconds: ours vs LSODA, both against Radau."""
    vals = dict(values, duration=horizon)
    res = simulate(vals)
    plant = PlantModel(plant_config(vals))
    sc, T, N = plant.sc, plant.T_ns * 1e-9, plant.sc.N
    torques = [float(u) for u in res.u]
    X0 = plant.X.copy()
    # (a) ours, open loop with the same torques, period by period as the lockstep plant node steps it
    t0 = time.perf_counter()
    ours = np.empty((len(torques), X0.size))
    for k, u in enumerate(torques):
        plant.update(plant.t_ns, u)
        ours[k] = plant.X
    t_ours = time.perf_counter() - t0
    assert np.array_equal(ours[-1], res.X[-1]), 'open-loop replay differs from the loop'
    # (c) reference
    t0 = time.perf_counter()
    ref = _per_period(sc, X0[:-1], torques, T, 'Radau', 1e-11, 1e-13)
    t_ref = time.perf_counter() - t0

    def errors(states):
        psi = float(np.max(np.abs(states[:, 0] - ref[:, 0])))
        tip = float(np.max(np.abs(states[:, 1:N + 1] @ sc.tip - ref[:, 1:N + 1] @ sc.tip)))
        return psi, tip

    e_ours = errors(ours[:, :-1])
    ladder, chosen = [], None
    for rtol in rtols:
        t0 = time.perf_counter()
        ls = _per_period(sc, X0[:-1], torques, T, 'LSODA', rtol, rtol * 1e-3)
        dt = time.perf_counter() - t0
        e = errors(ls)
        ladder.append({'rtol': rtol, 'atol': rtol * 1e-3, 'err_psi': e[0], 'err_tip': e[1], 'time_s': dt})
        print(f'    LSODA rtol {rtol:.1e}: err psi {e[0]:.2e} rad, tip {e[1]:.2e} m, {dt:.2f} s', flush=True)
        if e[0] <= e_ours[0] and e[1] <= e_ours[1]:
            chosen = ladder[-1]
            break
    return {'horizon_s': horizon, 'periods': len(torques), 'ours_time_s': t_ours, 'ours_err_psi': e_ours[0],
            'ours_err_tip': e_ours[1], 'radau_time_s': t_ref, 'lsoda_ladder': ladder, 'lsoda_matched': chosen,
            'lsoda_over_ours_time': (chosen['time_s'] / t_ours) if chosen else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--params-file', default=str(c.REPO / 'config' / 'A1.yaml'))
    ap.add_argument('--modes', default='5,20,50', help='N values (5,20,50)')
    ap.add_argument('--duration', type=float, default=200.0)
    ap.add_argument('--repeat', type=int, default=5)
    ap.add_argument('--horizon', type=float, default=10.0, help='seconds of the LSODA comparison (10)')
    ap.add_argument('--quick', action='store_true', help='tiny case: 5 s runs, 1 repeat, 0.2 s LSODA')
    ap.add_argument('--no-write', action='store_true', help='do not update bench/results.md')
    ap.add_argument('--label', help='results.md section of its own for this variant (default: the main one)')
    a = ap.parse_args(argv)
    if a.quick:
        a.duration, a.repeat, a.horizon = 5.0, 1, 0.2
    m = c.machine()
    print(f'machine: {c.machine_line(m)}; OPENBLAS_NUM_THREADS={os.environ.get("OPENBLAS_NUM_THREADS", "unset")}, '
          f'OPENBLAS_THREAD_TIMEOUT={os.environ.get("OPENBLAS_THREAD_TIMEOUT", "unset")}', flush=True)
    base = params.resolve(a.params_file, [f'duration:={a.duration}'])
    Ns = [int(x) for x in a.modes.split(',')]
    runs = {}
    for N in Ns:
        r = runs[N] = time_simulate(dict(base, num_modes=N), a.repeat)
        print(f'N = {N:3d}: simulate {a.duration:g} s in {r["wall_s"] * 1e3:.0f} ms (median of {a.repeat}; best '
              f'{r["wall_min_s"] * 1e3:.0f} ms, CPU {r["cpu_s"] * 1e3:.0f} ms) -> {r["rtf"]:.0f}x real time '
              f'({r["us_per_step"]:.1f} us/step; set-up {r["setup_ms"]:.1f} ms) | load {c.load_avg()[0]:.2f}',
              flush=True)
    n_lo, n_hi = min(Ns), max(Ns)
    cost = runs[n_hi]['wall_s'] / runs[n_lo]['wall_s']
    print(f'cost N = {n_hi} / N = {n_lo}: {cost:.2f}', flush=True)
    params_file = str(Path(a.params_file).resolve())
    step_code = STEP_CODE % {'params_file': params_file, 'periods': 2000 if a.quick else 20000}
    with tempfile.TemporaryDirectory() as tmp:
        tree = c.baseline_tree(tmp)
        old = c.run_in(tree, BASELINE_CODE % {'modes': Ns, 'params_file': params_file,
                                                    'duration': a.duration, 'repeat': a.repeat})
        old_step = c.run_in(tree, step_code)
    step = c.run_in(c.REPO, step_code)
    print(f"realtime plant step (two intervals, N = 5): p50 {step['p50_us']:.1f} us, p99 {step['p99_us']:.1f} us; "
          f"baseline p50 {old_step['p50_us']:.1f} us, p99 {old_step['p99_us']:.1f} us", flush=True)
    speedup = {N: old[str(N)] / r['wall_s'] for N, r in runs.items()}
    print('baseline ' + c.BASELINE + ': ' + ', '.join(f'N = {N}: {old[str(N)] * 1e3:.0f} ms ({speedup[N]:.1f}x ours)'
                                                     for N in Ns), flush=True)
    bsk = basilisk(a.duration, base['rate_hz'], a.repeat)
    bsk_ratio = bsk['wall_s'] / runs[n_lo]['wall_s'] if bsk else None
    if bsk:
        print(f"Basilisk {bsk['basilisk_version']} hub + 2 hinged panels, RK4: {bsk['wall_s'] * 1e3:.0f} ms "
              f'= {bsk_ratio:.1f}x ours at N = {n_lo}', flush=True)
    print(f'accuracy vs Radau, first {a.horizon:g} s of the case, N = {n_lo}:', flush=True)
    acc = accuracy(dict(base, num_modes=n_lo), a.horizon, LSODA_RTOLS[:2] if a.quick else LSODA_RTOLS)
    mt = acc['lsoda_matched']
    print(f"    ours: err psi {acc['ours_err_psi']:.2e} rad, tip {acc['ours_err_tip']:.2e} m, "
          f"{acc['ours_time_s'] * 1e3:.1f} ms; LSODA at matched accuracy: "
          + (f"rtol {mt['rtol']:.1e}, {mt['time_s']:.2f} s = {acc['lsoda_over_ours_time']:.0f}x ours"
             if mt else 'not reached on the ladder'), flush=True)

    rtf5 = runs[5]['rtf'] if 5 in runs else None
    fig = {'case': Path(a.params_file).stem, 'duration_s': a.duration, 'repeat': a.repeat,
           **{f'rtf_N{N}': c.rnd(r['rtf'], 1) for N, r in runs.items()},
           **{f'us_per_step_N{N}': c.rnd(r['us_per_step'], 2) for N, r in runs.items()},
           **{f'setup_ms_N{N}': c.rnd(r['setup_ms'], 2) for N, r in runs.items()},
           f'cost_N{n_hi}_over_N{n_lo}': c.rnd(cost), 'target_rtf_N5': TARGET_RTF_N5,
           'target_cost_ratio': TARGET_COST_N50_OVER_N5,
           'met_rtf_N5': (rtf5 >= TARGET_RTF_N5) if rtf5 else None,
           'met_cost_ratio': cost <= TARGET_COST_N50_OVER_N5,
           'ours_err_psi': acc['ours_err_psi'], 'ours_err_tip': acc['ours_err_tip'],
           'ours_time_s': c.rnd(acc['ours_time_s'], 4),
           'lsoda_rtol': mt['rtol'] if mt else None, 'lsoda_err_psi': mt['err_psi'] if mt else None,
           'lsoda_err_tip': mt['err_tip'] if mt else None, 'lsoda_time_s': c.rnd(mt['time_s'], 3) if mt else None,
           'lsoda_over_ours_time': c.rnd(acc['lsoda_over_ours_time'], 1), 'horizon_s': a.horizon,
           'baseline': c.BASELINE, **{f'baseline_ms_N{N}': c.rnd(old[str(N)] * 1e3, 1) for N in Ns},
           **{f'speedup_N{N}': c.rnd(x, 2) for N, x in speedup.items()}, 'target_speedup': TARGET_SPEEDUP,
           'met_speedup': speedup[n_lo] >= TARGET_SPEEDUP,
           'basilisk_ms': c.rnd(bsk['wall_s'] * 1e3, 1) if bsk else None, 'basilisk_over_ours': c.rnd(bsk_ratio, 2),
           'met_basilisk': (bsk_ratio >= TARGET_SPEEDUP) if bsk else None,
           'step_p50_us': c.rnd(step['p50_us'], 1), 'step_p99_us': c.rnd(step['p99_us'], 1),
           'baseline_step_p50_us': c.rnd(old_step['p50_us'], 1), 'baseline_step_p99_us': c.rnd(old_step['p99_us'], 1),
           'target_step_p99_us': TARGET_STEP_P99_US, 'met_step': step['p99_us'] <= TARGET_STEP_P99_US,
           'load_avg_end': c.load_avg()}
    fig['met'] = (bool(fig['met_rtf_N5']) and fig['met_cost_ratio'] and fig['met_speedup']
                  and fig['met_basilisk'] is not False and fig['met_step'])
    if not a.no_write:
        rows = [[N, r['wall_s'] * 1e3, r['us_per_step'], r['rtf'], r['rtf_best'], r['setup_ms'], old[str(N)] * 1e3,
                 speedup[N]] for N, r in runs.items()]
        lad = [[f"{x['rtol']:.1e}", f"{x['err_psi']:.2e}", f"{x['err_tip']:.2e}", x['time_s']] for x in acc['lsoda_ladder']]
        body = (f"simulate() of {fig['case']}, {a.duration:g} s at {base['rate_hz']:g} Hz, median of {a.repeat} in one "
                'process (best in brackets):\n\n'
                + c.table(['N', 'wall ms', 'µs/step', 'real-time factor', 'best RTF', 'set-up ms',
                           f'baseline {c.BASELINE} ms', 'speed-up'], rows)
                + f"\n\nCost N = {n_hi} / N = {n_lo}: {cost:.2f} (target <= {TARGET_COST_N50_OVER_N5:g}); speed-up "
                f"over the baseline at N = {n_lo}: {speedup[n_lo]:.1f}x (target >= {TARGET_SPEEDUP:g}); "
                + (f"Basilisk {bsk['basilisk_version']} (hub + 2 hinged panels, RK4, {bsk['torque']}): "
                   f"{bsk['wall_s'] * 1e3:.0f} ms = {bsk_ratio:.1f}x ours (target >= {TARGET_SPEEDUP:g}); "
                   if bsk else 'Basilisk not installed (pip install bsk): no anchor; ')
                + f"RTF at N = 5 target >= {TARGET_RTF_N5:g}; realtime plant step (a period of two intervals, "
                f"N = 5) p50 {step['p50_us']:.1f} us, p99 {step['p99_us']:.1f} us (target <= {TARGET_STEP_P99_US:g}; "
                f"baseline p99 {old_step['p99_us']:.1f} us). All targets: " + ('met' if fig['met'] else 'not met')
                + '.\n\n'
                f"Accuracy, first {a.horizon:g} s ({acc['periods']} periods, N = {n_lo}), torques of the loop held per "
                f"period, against Radau (rtol 1e-11, atol 1e-13): ours (PlantIntegrator) err psi "
                f"{acc['ours_err_psi']:.2e} rad, tip {acc['ours_err_tip']:.2e} m in {acc['ours_time_s'] * 1e3:.1f} ms. "
                'LSODA (one solve_ivp per period, atol = 1e-3 rtol):\n\n'
                + c.table(['rtol', 'err psi rad', 'err tip m', 'time s'], lad)
                + ('\n\nLSODA at matched accuracy (rtol ' + f"{mt['rtol']:.1e}): {mt['time_s']:.2f} s = "
                   f"{acc['lsoda_over_ours_time']:.0f}x our time." if mt else '\n\nLSODA did not reach our accuracy.'))
        c.update_results('sim_offline' + (f':{a.label}' if a.label else ''), 'Offline simulator (bench/sim_offline.py)' + (f' [{a.label}]' if a.label else ''), body, m,
                         'python bench/sim_offline.py ' + ' '.join(argv or sys.argv[1:]))
    c.print_json(fig)
    return 0


if __name__ == '__main__':
    sys.exit(main())
