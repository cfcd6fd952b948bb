# The paper's foam bed model (section 4.2, Table 3): inner 2009.5 x 1812.4 x 502.3 mm,
# standing on the lab floor (the floor is the bed floor), A = (2371.2, 1214.3, 0) mm,
# omega = 0.02 deg. Same scanner and mounting as paper-lab-calibration.yaml.
name: paper-lab-foam-bed
description: The paper's foam bed model on the lab floor.
seed: 2020
sensor:
  mode: 25hz-0.25deg
  dialect: cola-b
  r_m: 0.0168
  first_stamp_us: 97000000
platform:
  rate_deg_s: 12.0
  start_angle_deg: 0.0
  end_angle_deg: 180.0
  encoder:
    csv: { sample_rate_hz: 200, tick_deg: 0.001 }
mounting:                     # shared with paper-lab-calibration.yaml
  position_m: [1.1043, 1.7903, 2.6966]
  yaw_deg: -89.03
  roll_deg: 0.97
  pitch_deg: -0.55
  axis: down
range:
  sigma_m: 0.012
  bias_m: 0.0
  max_range_m: 20.0
  dropout_fraction: 0.005
objects:
  - type: ground
    rssi: 70
  - type: truck
    kind: foam_bed
    corner_a_m: [2.3712, 1.2143]
    heading_deg: -89.98       # cab side toward -y; omega = heading + 90 = 0.02 deg
