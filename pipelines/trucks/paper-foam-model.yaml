name: paper-foam-model
description: >
  The paper's foam bed model (inner 2009.5 x 1812.4 x 502.3 mm) standing on the lab floor:
  the bed floor is the ground itself, there is no cab (so the direction must be given).
extends: ../measure-base.yaml
stages:
  segment:
    floor_height_m: [-0.05, 0.05]
    board_height_max_m: 0.8
  corners:
    length_mm: [1800, 2200]
    width_mm: [1600, 2000]
    height_mm: [400, 600]
    repark_omega_deg: 0.5
