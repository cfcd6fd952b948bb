name: light
description: Light truck (bed about 4.2 x 2.1 m, boards 0.5 m, floor about 1 m up).
extends: ../measure-base.yaml
stages:
  segment:
    floor_height_m: [0.6, 1.4]
    board_height_max_m: 0.9
  corners:
    length_mm: [3600, 5000]
    width_mm: [1800, 2300]
    height_mm: [350, 750]
    repark_omega_deg: 1.0
