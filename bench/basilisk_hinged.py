#!/usr/bin/env python3
"""Outside anchor for "who is faster": Basilisk (PyPI ``bsk``) integrating a hub with two hinged rigid panels
over case A1's horizon (200 s of sim time at 100 Hz), timed in this process.

The scenario, built with Basilisk's own Python API and sized like flexsat A1:

* spacecraft.Spacecraft hub, J = 3972 kg m^2 about every axis, pitch = rotation about body +y (b2);
* two hingedRigidBodyStateEffector panels, 6 kg each (0.2 kg/m x 30 m), hinged at r = +-1 m on b1 with the
  hinge axis along b2, spring k and damper c chosen so that a panel on a clamped hub rings at 1.0 rad/s with
  1 % damping (on the free hub the pitch-coupled mode is then at about 1.41 rad/s);
* svIntegrators.svIntegratorRK4 on one task of step 1 / rate (0.01 s): the hub's 12 states plus 2 x 2 panel
  states, no gravity, no other effector;
* a hub torque through extForceTorque, one of (--torque):
    pd     (default) a PD pitch law in Python, a sysModel.SysModel subclass in the same task that reads the
           spacecraft state message and writes extForceTorque's command message every step: the closest
           match to our simulate(), a Python controller sampling the plant at 100 Hz. Gains from the
           rigid inertia, omega_n 0.07 rad/s and zeta 1 toward a 1 rad pitch (the A1 reference filter);
    mrp    the same loop in Basilisk's C flight software (simpleNav -> inertial3D -> attTrackingError ->
           mrpFeedback), gains matched for small angles: Basilisk's own closed loop, no Python per step;
    const  a constant 1 N m on the hub (extTorquePntB_B): the dynamics alone, open loop.

Timed: the set-up (building the modules, InitializeSimulation) and, separately, ExecuteSimulation alone
(wall time, median and minimum of --repeat runs after one short warm-up; each run on a freshly built
simulation). Physics check (not timed): the final pitch and panel angles against an exact zero-order-hold
discretisation of the linearised planar model (hub + the symmetric panel mode) under the same torque law.

    python bench/basilisk_hinged.py                          # 200 s at 100 Hz, PD in Python, 3 repeats
    python bench/basilisk_hinged.py --repeat 5 --torque mrp
    python bench/basilisk_hinged.py --duration 20 --repeat 1  # quick

Prints a human summary and ends with one JSON line. Exits 3 (one line on stderr) if Basilisk cannot be
imported, so that a caller can skip the comparison. Does not import flexsat_ros.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time

import numpy as np

# ------------------------------------------------------------------------------------------ the scenario

J_HUB = 3972.0              # kg m^2, hub inertia about the pitch axis (flexsat A1 hub_inertia)
M_HUB = 500.0               # kg, hub mass (flexsat has no translation; it only enters the panels' coupling)
RHO = 0.2                   # kg/m, panel mass per length (A1 mass_per_length)
LENGTH = 30.0               # m, panel length (A1 appendage_length)
R_HINGE = 1.0               # m, hinge offset from the hub centre (A1 hub_radius)
WIDTH = 1.0                 # m, panel width: only sets the small inertia about the panel's long axis
W_CLAMPED = 1.0             # rad/s, panel frequency on a clamped hub
ZETA_PANEL = 0.01           # damping ratio of that mode
TARGET = 1.0                # rad, pitch the closed loops steer to (A1 target_pitch)
WN, ZETA_C = 0.07, 1.0      # rad/s, -: closed-loop rigid-body poles (A1 reference omega_c, zeta_c)
CONST_TORQUE = 1.0          # N m, --torque const

M_PANEL = RHO * LENGTH                       # 6 kg
D_COM = LENGTH / 2                           # hinge to panel centre of mass
I_S2 = M_PANEL * LENGTH ** 2 / 12            # about the hinge axis through the centre of mass: 450
I_S1 = M_PANEL * WIDTH ** 2 / 12             # about the long axis
I_HINGE = I_S2 + M_PANEL * D_COM ** 2        # about the hinge: 1800
K_PANEL = I_HINGE * W_CLAMPED ** 2           # N m/rad
C_PANEL = 2 * ZETA_PANEL * W_CLAMPED * I_HINGE   # N m s/rad
I_TOTAL = J_HUB + 2 * (I_S2 + M_PANEL * (R_HINGE + D_COM) ** 2)     # rigid pitch inertia: 7944
C_COUPLE = I_HINGE + M_PANEL * R_HINGE * D_COM                      # hub-panel inertia coupling: 1890
KP = I_TOTAL * WN ** 2                       # N m/rad
KD = 2 * ZETA_C * WN * I_TOTAL               # N m s/rad

TORQUES = {
    'pd': f'PD in Python (sysModel.SysModel, every step): u = -{KP:.1f} (psi - {TARGET:g}) - {KD:.0f} psi_dot N m',
    'mrp': f'PD in Basilisk C FSW (simpleNav, inertial3D, attTrackingError, mrpFeedback K {4 * KP:.1f}, '
           f'P {KD:.0f}, no integral) toward {TARGET:g} rad pitch',
    'const': f'constant {CONST_TORQUE:g} N m about pitch (extTorquePntB_B), open loop',
}


def modes() -> dict:
    """Frequencies of the planar linear model: the antisymmetric panel mode (the hub does not move; equal to
    the clamped frequency) and the symmetric one coupled with the free hub's pitch."""
    m = np.array([[I_TOTAL, 2 * C_COUPLE], [2 * C_COUPLE, 2 * I_HINGE]])
    k = np.diag([0.0, 2 * K_PANEL])
    lam = np.linalg.eigvals(np.linalg.solve(m, k)).real
    coupled = math.sqrt(max(lam))
    i_eff = I_HINGE - 2 * C_COUPLE ** 2 / I_TOTAL
    return {'clamped_rad_s': W_CLAMPED, 'coupled_rad_s': coupled,
            'coupled_zeta': C_PANEL / (2 * math.sqrt(K_PANEL * i_eff))}


# ------------------------------------------------------------------------------------------ Basilisk

def import_basilisk() -> dict:
    """Basilisk's modules, or exit 3 with one line on stderr."""
    try:
        import Basilisk
        from Basilisk.architecture import messaging, sysModel
        from Basilisk.fswAlgorithms import attTrackingError, inertial3D, mrpFeedback
        from Basilisk.simulation import (
            extForceTorque,
            hingedRigidBodyStateEffector,
            simpleNav,
            spacecraft,
            svIntegrators,
        )
        from Basilisk.utilities import SimulationBaseClass
    except Exception as exc:  # noqa: BLE001 - ImportError, or an OSError from a shared library that does not load
        print(f'basilisk_hinged: Basilisk is not importable ({type(exc).__name__}: {exc}); '
              f'pip install bsk', file=sys.stderr)
        sys.exit(3)
    return {'version': getattr(Basilisk, '__version__', 'unknown'), 'messaging': messaging,
            'sysModel': sysModel, 'attTrackingError': attTrackingError, 'inertial3D': inertial3D,
            'mrpFeedback': mrpFeedback, 'extForceTorque': extForceTorque, 'simpleNav': simpleNav,
            'hinged': hingedRigidBodyStateEffector, 'spacecraft': spacecraft, 'svIntegrators': svIntegrators,
            'SimulationBaseClass': SimulationBaseClass}


def pd_class(bsk: dict):
    """The Python PD controller as a Basilisk module (a class made once per process)."""
    messaging = bsk['messaging']

    class PitchPD(bsk['sysModel'].SysModel):
        def __init__(self):
            super().__init__()
            self.scStateInMsg = messaging.SCStatesMsgReader()
            self.cmdTorqueOutMsg = messaging.CmdTorqueBodyMsg()
            self.payload = messaging.CmdTorqueBodyMsgPayload()

        def Reset(self, CurrentSimNanos):
            pass

        def UpdateState(self, CurrentSimNanos):
            state = self.scStateInMsg()
            psi = 4.0 * math.atan(state.sigma_BN[1])        # MRP of a rotation about b2: tan(psi / 4) b2
            u = -KP * (psi - TARGET) - KD * state.omega_BN_B[1]
            self.payload.torqueRequestBody = [0.0, u, 0.0]
            self.cmdTorqueOutMsg.write(self.payload, CurrentSimNanos, self.moduleID)

    return PitchPD


def build(bsk: dict, torque: str, rate: float, duration: float, pd_cls) -> dict:
    """A fresh simulation, initialised and ready for ExecuteSimulation. Holds every module (Basilisk keeps
    raw pointers: a module or integrator that Python frees mid-run is a crash)."""
    sim = bsk['SimulationBaseClass'].SimBaseClass()
    proc = sim.CreateNewProcess('dynProcess')
    step_ns = round(1e9 / rate)
    proc.addTask(sim.CreateNewTask('dynTask', step_ns))
    keep = {'sim': sim}

    sc = bsk['spacecraft'].Spacecraft()
    sc.ModelTag = 'hub'
    sc.hub.mHub = M_HUB
    sc.hub.r_BcB_B = [[0.0], [0.0], [0.0]]
    sc.hub.IHubPntBc_B = [[J_HUB, 0.0, 0.0], [0.0, J_HUB, 0.0], [0.0, 0.0, J_HUB]]
    sc.hub.sigma_BNInit = [[0.0], [0.0], [0.0]]
    sc.hub.omega_BN_BInit = [[0.0], [0.0], [0.0]]
    keep['integrator'] = bsk['svIntegrators'].svIntegratorRK4(sc)
    sc.setIntegrator(keep['integrator'])
    sim.AddModelToTask('dynTask', sc)           # equal priorities run in the order added
    keep['sc'] = sc

    # The panel's centre of mass sits at r_HB - d sHat1 and it turns about sHat2 = hHat2 (Basilisk's
    # convention): hHat1 points from the panel back to the hub, hHat2 = b2 for both, so theta > 0 is a
    # positive rotation about +b2 for either panel and theta1 = theta2 is the mode the pitch torque excites.
    panels = []
    for side, dcm in ((1.0, [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]),
                      (-1.0, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])):
        p = bsk['hinged'].HingedRigidBodyStateEffector()
        p.ModelTag = f'panel{len(panels) + 1}'
        p.mass = M_PANEL
        p.IPntS_S = [[I_S1, 0.0, 0.0], [0.0, I_S2, 0.0], [0.0, 0.0, I_S1 + I_S2]]
        p.d = D_COM
        p.k = K_PANEL
        p.c = C_PANEL
        p.r_HB_B = [[side * R_HINGE], [0.0], [0.0]]
        p.dcm_HB = dcm
        p.thetaInit = 0.0
        p.thetaDotInit = 0.0
        sc.addStateEffector(p)
        sim.AddModelToTask('dynTask', p)
        panels.append(p)
    keep['panels'] = panels

    ext = bsk['extForceTorque'].ExtForceTorque()
    ext.ModelTag = 'hubTorque'
    sc.addDynamicEffector(ext)
    keep['ext'] = ext
    if torque == 'const':
        ext.extTorquePntB_B = [[0.0], [CONST_TORQUE], [0.0]]
    elif torque == 'pd':
        # after the spacecraft: reads the state at t_k, its torque is held over [t_k, t_k+1]
        ctrl = pd_cls()
        ctrl.ModelTag = 'pitchPD'
        ctrl.scStateInMsg.subscribeTo(sc.scStateOutMsg)
        sim.AddModelToTask('dynTask', ctrl)
        ext.cmdTorqueInMsg.subscribeTo(ctrl.cmdTorqueOutMsg)
        keep['ctrl'] = ctrl
    else:   # mrp
        nav = bsk['simpleNav'].SimpleNav()
        nav.ModelTag = 'nav'
        nav.scStateInMsg.subscribeTo(sc.scStateOutMsg)
        ref = bsk['inertial3D'].inertial3D()
        ref.ModelTag = 'ref'
        ref.sigma_R0N = [0.0, math.tan(TARGET / 4), 0.0]
        err = bsk['attTrackingError'].attTrackingError()
        err.ModelTag = 'attError'
        err.attNavInMsg.subscribeTo(nav.attOutMsg)
        err.attRefInMsg.subscribeTo(ref.attRefOutMsg)
        veh = bsk['messaging'].VehicleConfigMsgPayload()
        veh.ISCPntB_B = [I_TOTAL, 0.0, 0.0, 0.0, I_TOTAL, 0.0, 0.0, 0.0, I_TOTAL]
        veh_msg = bsk['messaging'].VehicleConfigMsg().write(veh)
        fb = bsk['mrpFeedback'].mrpFeedback()
        fb.ModelTag = 'mrpFeedback'
        fb.K = 4 * KP            # sigma ~ angle / 4 for small angles
        fb.P = KD
        fb.Ki = -1.0             # no integral term
        fb.guidInMsg.subscribeTo(err.attGuidOutMsg)
        fb.vehConfigInMsg.subscribeTo(veh_msg)
        ext.cmdTorqueInMsg.subscribeTo(fb.cmdTorqueOutMsg)
        for mod in (nav, ref, err, fb):
            sim.AddModelToTask('dynTask', mod)
        keep.update(nav=nav, ref=ref, err=err, fb=fb, veh_msg=veh_msg)
    sim.AddModelToTask('dynTask', ext)          # last: reads the command written this step
    sim.InitializeSimulation()
    sim.ConfigureStopTime(round(duration * 1e9))
    return keep


def final_state(keep: dict) -> dict:
    st = keep['sc'].scStateOutMsg.read()
    # the panels' hingedRigidBodyOutMsg is written only while something subscribes to it (isLinked): read the
    # integrated states instead of linking a reader that would cost a write per step
    states = keep['sc'].dynManager
    thetas = [states.getStateObject(p.nameOfThetaState).getState()[0][0] for p in keep['panels']]
    return {'pitch_rad': 4.0 * math.atan(st.sigma_BN[1]), 'pitch_rate_rad_s': st.omega_BN_B[1],
            'panel_theta_rad': thetas, 'off_axis_rate_rad_s': math.hypot(st.omega_BN_B[0], st.omega_BN_B[2]),
            'sim_time_s': keep['sim'].TotalSim.CurrentNanos * 1e-9}


def run_once(bsk: dict, torque: str, rate: float, duration: float, pd_cls) -> dict:
    t0 = time.perf_counter()
    keep = build(bsk, torque, rate, duration, pd_cls)
    setup = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    keep['sim'].ExecuteSimulation()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {'wall_s': wall, 'cpu_s': cpu, 'setup_s': setup, 'final': final_state(keep)}


# ------------------------------------------------------------------------------------------ reference

def reference(torque: str, rate: float, duration: float) -> dict:
    """Exact zero-order-hold steps of the linear planar model q = (psi, theta), theta1 = theta2 = theta:
    M q'' + C q' + K q = (u, 0), u held over each period from the state at its start, as in the loop."""
    m = np.array([[I_TOTAL, 2 * C_COUPLE], [2 * C_COUPLE, 2 * I_HINGE]])
    minv = np.linalg.inv(m)
    a = np.zeros((5, 5))
    a[0:2, 2:4] = np.eye(2)
    a[2:4, 0:2] = -minv @ np.diag([0.0, 2 * K_PANEL])
    a[2:4, 2:4] = -minv @ np.diag([0.0, 2 * C_PANEL])
    a[2:4, 4] = minv[:, 0]
    at, phi, term = a / rate, np.eye(5), np.eye(5)
    for n in range(1, 30):                      # ||A T|| ~ 0.03: the series is exact to rounding
        term = term @ at / n
        phi = phi + term
    f, g = phi[:4, :4], phi[:4, 4]
    x = np.zeros(4)
    for _ in range(round(duration * rate)):
        if torque == 'const':
            u = CONST_TORQUE
        elif torque == 'pd':
            u = -KP * (x[0] - TARGET) - KD * x[2]
        else:                                   # mrpFeedback on the MRP error tan((psi - target) / 4)
            u = -4 * KP * math.tan((x[0] - TARGET) / 4) - KD * x[2]
        x = f @ x + g * u
    return {'pitch_rad': x[0], 'pitch_rate_rad_s': x[2], 'panel_theta_rad': x[1]}


# ------------------------------------------------------------------------------------------ main

def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--duration', type=float, default=200.0, help='sim seconds (default 200, case A1)')
    ap.add_argument('--rate', type=float, default=100.0, help='task rate in Hz: RK4 step 1 / rate (default 100)')
    ap.add_argument('--repeat', type=int, default=3, help='timed runs after the warm-up (default 3)')
    ap.add_argument('--torque', choices=sorted(TORQUES), default='pd', help='hub torque (default pd)')
    args = ap.parse_args()
    if args.duration <= 0 or args.rate <= 0 or args.repeat < 1:
        ap.error('--duration and --rate must be > 0, --repeat >= 1')

    load0 = [round(x, 2) for x in os.getloadavg()]
    t0 = time.perf_counter()
    bsk = import_basilisk()
    import_s = time.perf_counter() - t0
    pd_cls = pd_class(bsk)

    run_once(bsk, args.torque, args.rate, min(args.duration, 1.0), pd_cls)       # warm-up
    runs = [run_once(bsk, args.torque, args.rate, args.duration, pd_cls) for _ in range(args.repeat)]
    load1 = [round(x, 2) for x in os.getloadavg()]
    walls = [r['wall_s'] for r in runs]
    wall = statistics.median(walls)
    fin = runs[-1]['final']
    ref = reference(args.torque, args.rate, args.duration)
    md = modes()
    steps = round(args.duration * args.rate)

    print(f"Basilisk {bsk['version']}: hub + 2 hinged panels, RK4 at {1e3 / args.rate:g} ms, {args.duration:g} s "
          f"({steps} steps), torque {args.torque}: ExecuteSimulation {wall:.3f} s median of {args.repeat} "
          f"(min {min(walls):.3f}, cpu {statistics.median(r['cpu_s'] for r in runs):.3f}), "
          f"{args.duration / wall:.0f}x real time, {1e6 * wall / steps:.1f} us/step; set-up "
          f"{1e3 * statistics.median(r['setup_s'] for r in runs):.1f} ms; import {import_s:.2f} s; "
          f"load average {load0[0]:.2f} -> {load1[0]:.2f} on {os.cpu_count()} cores")
    print(f"  torque: {TORQUES[args.torque]}")
    print(f"  panels: {M_PANEL:g} kg, {LENGTH:g} m, hinge at {R_HINGE:g} m, k {K_PANEL:.0f} N m/rad, "
          f"c {C_PANEL:.1f} N m s/rad; {md['clamped_rad_s']:.3f} rad/s clamped (zeta {ZETA_PANEL:g}), "
          f"{md['coupled_rad_s']:.3f} rad/s coupled with the free hub (zeta {md['coupled_zeta']:.4f})")
    th, th_ref = fin['panel_theta_rad'], ref['panel_theta_rad']
    print(f"  at t = {fin['sim_time_s']:g} s: pitch {fin['pitch_rad']:.6f} rad (linear ZOH reference "
          f"{ref['pitch_rad']:.6f}, diff {fin['pitch_rad'] - ref['pitch_rad']:.1e}), pitch rate "
          f"{fin['pitch_rate_rad_s']:.3e} rad/s (ref {ref['pitch_rate_rad_s']:.3e}), panel theta "
          f"{th[0]:.4e} / {th[1]:.4e} rad (ref {th_ref:.4e}, diff {th[0] - th_ref:.1e}), "
          f"off-axis rate {fin['off_axis_rate_rad_s']:.1e} rad/s")

    figures = {'basilisk_version': bsk['version'], 'duration_s': args.duration, 'rate_hz': args.rate,
               'integrator': 'RK4', 'panels': 2, 'repeat': args.repeat, 'wall_s': round(wall, 4),
               'wall_min_s': round(min(walls), 4),
               'setup_s': round(statistics.median(r['setup_s'] for r in runs), 4),
               'rtf': round(args.duration / wall, 1), 'torque': TORQUES[args.torque],
               'torque_mode': args.torque, 'cpu_s': round(statistics.median(r['cpu_s'] for r in runs), 4),
               'import_s': round(import_s, 3), 'load_avg_start': load0, 'load_avg_end': load1,
               'pitch_final_rad': round(fin['pitch_rad'], 6),
               'panel_theta_final_rad': [float(f'{t:.6g}') for t in th],
               'panel_freq_rad_s': {'clamped': round(md['clamped_rad_s'], 4), 'coupled': round(md['coupled_rad_s'], 4)}}
    print(json.dumps(figures, separators=(', ', ': ')), flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
