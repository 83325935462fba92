# Dispersion campaign around case A3 (half the damping) with stiffness, beam mass and length dispersed
# too. flexsat campaign run config/campaign_A3.yaml --out runs/A3
name: A3-dispersed
base:
  params_file: A3.yaml
runs: 500
seed: 3
dispersions:
  damping_coefficient: {dist: uniform, low: 136.25, high: 408.75}    # CI 0.25 to 0.75 of nominal
  bending_stiffness: {dist: truncnormal, mean: 1500.0, sigma: 150.0, low: 1050.0, high: 1950.0}
  mass_per_length: {dist: lognormal, median: 0.2, sigma: 0.1}
  appendage_length: {dist: uniform, low: 28.5, high: 31.5}           # Lb +-5 %
  hub_inertia: {dist: normal, mean: 3972.0, sigma: 200.0}
requirements:
  - max_abs_torque <= 50
  - max_abs_tip_deflection <= 2.0
  - abs(final_tip_deflection) <= 0.05
  - abs(final_pitch_error_deg) <= 0.01
