# Loading bay with a light truck (bed 4.2 x 2.1 m, boards 0.5 m), parked 0.7 deg off straight
# (under the light type's 1.0 deg repark threshold: the demo measures it).
name: bay-light-truck
description: Loading bay, light truck.
seed: 102
sensor:
  mode: 25hz-0.25deg
  dialect: cola-a
  r_m: 0.0168
  first_stamp_us: 4290000000  # the u32 stamp wraps during the sweep
  scan_period_us: 40020       # this unit runs slightly slow, as real scanners do
platform:
  rate_deg_s: 12.0
  start_angle_deg: -90.0
  end_angle_deg: 90.0
  ripple: { amplitude_deg_s: 0.15, period_s: 2.5 }
  encoder:
    telegram: { ticks_per_rev: 144000, zero_ticks: 4294990000, sign: 1 }  # wraps too
mounting:                     # shared by every bay-*.yaml scene
  position_m: [3.2, 6.5, 6.0]
  yaw_deg: 30.0
  roll_deg: 0.4
  pitch_deg: -0.7
  axis: down
range:
  sigma_m: 0.012
  bias_m: 0.010
  bias_slope_m_per_deg: 0.00005
  max_range_m: 20.0
  dropout_fraction: 0.01
  dust_fraction: 0.002
  dust_range_m: [0.3, 3.0]
objects:
  - type: ground
  - type: truck
    kind: light
    centre_m: [3.2, 5.3]  # under the scanner: every inner board face is in view
    heading_deg: -89.3        # cab toward -y; omega = +0.7 deg
