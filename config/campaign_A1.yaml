# Dispersion campaign around case A1 (the paper's nominal run): inertia, stiffness, damping, beam mass
# and the adaptation weight gamma not what the design assumed. flexsat campaign run config/campaign_A1.yaml --out runs/A1
name: A1-dispersed
base:
  params_file: A1.yaml
runs: 1000
seed: 2007
dispersions:
  hub_inertia: {dist: uniform, low: 3177.6, high: 4766.4}            # J +-20 %
  appendage_inertia: {dist: truncnormal, mean: 500.0, sigma: 50.0, low: 400.0, high: 600.0}
  bending_stiffness: {dist: lognormal, median: 1500.0, sigma: 0.1}    # EI, about +-10 % (1 sigma)
  damping_coefficient: {dist: uniform, low: 272.5, high: 817.5}       # CI from half to 1.5 times
  gamma: {dist: choice, values: [0.005, 0.01, 0.02]}
requirements:
  - max_abs_torque <= 50
  - max_abs_tip_deflection <= 2.0
  - abs(final_pitch_error_deg) <= 0.01
  - settling_time <= 150
