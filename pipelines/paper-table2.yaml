name: paper-table2
description: >
  Reproduces the paper's section 4.1 (Wang, Huang, Xue 2019): the calibration from its fitted
  plane equations (4)-(6), and the paper's own linear solve from the four point pairs of its
  Table 2. Both write a calibration file; compare `rotation_from_world` with the printed T
  (which is T_RW) and diagnostics.special_points with Table 2. The paper works in mm; these
  options are in metres (plane offsets and points divided by 1000).
params:
  from_planes: out/paper-planes-calibration.yaml
  from_pairs: out/paper-pairs-calibration.yaml
stages:
  from_equations:
    type: calibrate_321
    output: ${from_planes}
    # a x + b y + c z + d = 0 in R, as printed (rounded to 3 decimals).
    planes:
      ground: [-0.009, 0.017, 0.998, -2.696908]    # (4)
      board_x: [0.999, 0.017, 0.042, -1.875577]    # (5)
      board_y: [-0.017, 0.999, 0.028, -1.225352]   # (6)
    # E, F, G at the paper's distances from o2 along x, y, z (Table 2).
    special_points_m: [1.16895, 1.72822, 2.66777]
  from_point_pairs:
    type: calibrate_321
    output: ${from_pairs}
    point_pairs:
      - { name: o2, world_m: [0, 0, 0], rotation_m: [1.74517, 1.18029, 2.69393] }
      - { name: E, world_m: [1.16895, 0, 0], rotation_m: [1.76464, 0.01168, 2.71434] }
      - { name: F, world_m: [0, 1.72822, 0], rotation_m: [0.01727, 1.15121221, 2.67768] }
      - { name: G, world_m: [0, 0, 2.66777], rotation_m: [1.77102, 1.13413, 0.02668] }
