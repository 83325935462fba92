# Case A3: A1 with half the structural damping, CI = 272.5 (Fig. 4).
# Maganti & Singh (2007), Section 4. Units SI, angles in radians; see README for each name.
# Use: flexsat sim --params-file config/A3.yaml, or ros2 run flexsat_ros <node> --ros-args --params-file config/A3.yaml
/**/plant:
  ros__parameters:
    num_modes: 5
    hub_inertia: 3972.0
    appendage_inertia: 500.0
    mass_per_length: 0.2
    bending_stiffness: 1500.0
    damping_coefficient: 272.5
    appendage_length: 30.0
    hub_radius: 1.0
    orbit_altitude: 400000.0
    rate_hz: 100.0
    duration: 200.0
    clock_mode: lockstep
    torque_timeout: 1.0
    timeout_action: hold
    disturbance_enabled: false
    disturbance_amplitude: 1.0
    disturbance_time_constant: 0.5
    disturbance_seed: 0
/**/controller:
  ros__parameters:
    lam: 100.0
    gamma: 0.01
    Gamma: [0.02, 0.03, 0.04]
    sigma: 0.0
    rate_convention: divide
    ky_hat_initial: -100000.0
    U_hat_initial: [0.0, 0.0, 0.0]
    torque_limit: 0.0
    adaptation_enabled: true
/**/reference:
  ros__parameters:
    zeta_c: 1.0
    omega_c: 0.07
    target_pitch: 1.0
