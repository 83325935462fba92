# Dispersion campaign around case A4 (random disturbance torque): a fresh disturbance realization per run,
# its amplitude and time constant dispersed, and the inertias off. flexsat campaign run
# config/campaign_A4.yaml --out runs/A4
name: A4-dispersed
base:
  params_file: A4.yaml
runs: 500
seed: 4
dispersions:
  disturbance_seed: {dist: seed}
  disturbance_amplitude: {dist: uniform, low: 0.5, high: 2.0}
  disturbance_time_constant: {dist: lognormal, median: 0.5, sigma: 0.3}
  hub_inertia: {dist: uniform, low: 3177.6, high: 4766.4}
  appendage_inertia: {dist: truncnormal, mean: 500.0, sigma: 50.0, low: 400.0, high: 600.0}
requirements:
  - max_abs_torque <= 50
  - max_abs_tip_deflection <= 2.0
  - abs(final_pitch_error_deg) <= 0.01
  - settling_time <= 150
