# Dispersion campaign around case A2 (k_hat_y(0) = 0: the law starts with no output feedback) with the
# structure not what was assumed. flexsat campaign run config/campaign_A2.yaml --out runs/A2
name: A2-dispersed
base:
  params_file: A2.yaml
runs: 500
seed: 2
dispersions:
  hub_inertia: {dist: uniform, low: 3177.6, high: 4766.4}            # J +-20 %
  bending_stiffness: {dist: lognormal, median: 1500.0, sigma: 0.1}
  damping_coefficient: {dist: truncnormal, mean: 545.0, sigma: 100.0, low: 272.5, high: 817.5}
  ky_hat_initial: {dist: uniform, low: -1000.0, high: 0.0}           # around the paper's 0
  gamma: {dist: choice, values: [0.005, 0.01, 0.02]}
requirements:
  - max_abs_torque <= 100
  - max_abs_tip_deflection <= 2.0
  - max_abs_pitch_error_deg <= 1.0
  - abs(final_pitch_error_deg) <= 0.05
