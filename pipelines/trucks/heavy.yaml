name: heavy
description: Heavy truck (bed about 9.6 x 2.4 m, boards 0.8 m, floor about 1.3 m up).
extends: ../measure-base.yaml
stages:
  segment:
    floor_height_m: [0.9, 1.8]
    board_height_max_m: 1.3
  corners:
    length_mm: [8500, 10500]
    width_mm: [2200, 2600]
    height_mm: [600, 1100]
    repark_omega_deg: 1.0
