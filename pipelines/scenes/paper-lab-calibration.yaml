# The paper's lab (Wang, Huang, Xue 2019, section 4.1): the scanner hangs 2.7 m above the
# floor with the rotation axis pointing down; the floor and two hanging 2 m x 2 m boards
# above the x and y axes of W form the three-plane target. The mounting (position, yaw and
# the ~1 deg installation errors) reproduce the paper's printed T_RW, orthonormalised: o2 at
# (1745, 1180, 2694) mm in R.
name: paper-lab-calibration
description: Three-plane calibration target in the paper's lab (floor + two hanging boards).
seed: 2019
sensor:
  mode: 25hz-0.25deg          # 1081 beams; the paper's "0.25 deg at 50 Hz" is not an LMS1xx mode
  dialect: cola-b
  r_m: 0.0168
  first_stamp_us: 52000000
platform:
  rate_deg_s: 12.0
  start_angle_deg: 0.0
  end_angle_deg: 180.0        # half a turn: the 270 deg fan covers the whole lower hemisphere
  encoder:
    csv: { sample_rate_hz: 200, tick_deg: 0.001 }
mounting:                     # shared with paper-lab-foam-bed.yaml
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
  - type: calibration_target
    rssi: 160
    x_board: { start_m: 0.3, width_m: 2.0, height_m: 2.0, bottom_m: 0.25, thickness_m: 0.004, tilt_deg: 1.6 }
    y_board: { start_m: 0.3, width_m: 2.0, height_m: 2.0, bottom_m: 0.25, thickness_m: 0.004, tilt_deg: -1.1, yaw_deg: 0.7 }
