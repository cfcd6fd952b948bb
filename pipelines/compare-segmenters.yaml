name: compare-segmenters
description: >
  Measures one truck sweep twice, side by side: the cloud in W goes to the built-in
  segment_bed and to a segmenter plugin in parallel branches, each followed by its own
  bed_corners, so report.json holds both measurements (stages `measure_builtin` and
  `measure_plugin`). Both segmenters get the same parking region and truck options. The
  plugin is found by `plugin` (a name on BEDSCAN_PLUGIN_PATH or next to bedscan) or
  `plugin_path`; it must accept segment_bed's options (the shipped `bands` does).
  The defaults describe the paper's lab foam bed model (pipelines/scenes/paper-lab-foam-bed.yaml);
  give the capture, the encoder log and the calibration of your sweep.
params:
  angle_source: auto       # how the platform angle is known: encoder_log | encoder_block | rate
                           # (auto: the first given of encoder, ticks_per_rev, rate_deg_s;
                           # docs/angle-source.md has an example of each)
  encoder: ""              # encoder_log: encoder log CSV (time_us,alpha_deg)
  ticks_per_rev: null      # encoder_block: ticks per platform revolution (of your bay's encoder)
  zero_ticks: null         # encoder_block: tick count at alpha = 0 (of your bay's mount)
  rate_deg_s: null         # rate: constant platform rate, deg/s (0 for a standing scanner)
  capture: data/capture.cola
  r_m: 0.0168
  time_offset_s: 0.0
  range_offset_m: null        # metres; null: from `calibration`
  calibration: out/calibration.yaml  # written by pipelines/calibrate.yaml (or give world_from_rotation and calibration "")
  world_from_rotation: null   # or the matrix inline (4 rows)
  sensor_position: null       # W position of the rotation centre; null: from `calibration`
  plugin: bands
  plugin_path: ""
  region_min: [0.0, 0.6, -0.3]
  region_max: [3.0, 3.8, 1.5]
  cab_toward: "-y"
  floor_height_m: [-0.05, 0.05]
  board_height_max_m: 0.8
  length_mm: [1900, 2100]
  width_mm: [1700, 1900]
  height_mm: [450, 550]
  repark_omega_deg: 1.0
stages:
  decode:
    type: decode_sick
    file: ${capture}
  deskew:
    type: deskew
    inputs: [decode]
    angle_source: ${angle_source}
    encoder_log: ${encoder}
    ticks_per_rev: ${ticks_per_rev}
    zero_ticks: ${zero_ticks}
    rate_deg_s: ${rate_deg_s}
    r_m: ${r_m}
    time_offset_s: ${time_offset_s}
    range_offset_m: ${range_offset_m}
  world:
    type: transform
    inputs: [deskew]
    calibration: ${calibration}
    world_from_rotation: ${world_from_rotation}
  segment_builtin:
    type: segment_bed
    inputs: [world]
    region_min: ${region_min}
    region_max: ${region_max}
    cab_toward: ${cab_toward}
    floor_height_m: ${floor_height_m}
    board_height_max_m: ${board_height_max_m}
  segment_plugin:
    type: plugin
    inputs: [world]
    name: ${plugin}
    path: ${plugin_path}
    region_min: ${region_min}
    region_max: ${region_max}
    cab_toward: ${cab_toward}
    floor_height_m: ${floor_height_m}
    board_height_max_m: ${board_height_max_m}
  measure_builtin:
    type: bed_corners
    inputs: [segment_builtin]
    calibration: ${calibration}
    sensor_position: ${sensor_position}
    length_mm: ${length_mm}
    width_mm: ${width_mm}
    height_mm: ${height_mm}
    repark_omega_deg: ${repark_omega_deg}
  measure_plugin:
    type: bed_corners
    inputs: [segment_plugin]
    calibration: ${calibration}
    sensor_position: ${sensor_position}
    length_mm: ${length_mm}
    width_mm: ${width_mm}
    height_mm: ${height_mm}
    repark_omega_deg: ${repark_omega_deg}
