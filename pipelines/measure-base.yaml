name: measure-base
description: >
  Measure a parked truck's bed from one sweep: decode the capture, deskew every beam
  with its own platform angle and the calibration's range offset, transform into the loading
  frame W, label (inside the bay's parking region) the bed's surfaces and
  measure corners A-D, length, width, height and omega with their 1-sigma. A truck type
  extends this file (pipelines/trucks/*.yaml) with its size ranges, cab direction and repark
  threshold. Defaults fit the bundled loading-bay scenes (pipelines/scenes/bay-*.yaml).
params:
  angle_source: auto       # how the platform angle is known: encoder_log | encoder_block | rate
                           # (auto: the first given of encoder, ticks_per_rev, rate_deg_s;
                           # docs/angle-source.md has an example of each)
  encoder: ""              # encoder_log: encoder log CSV (time_us,alpha_deg)
  ticks_per_rev: null      # encoder_block: ticks per platform revolution (of your bay's encoder)
  zero_ticks: null         # encoder_block: tick count at alpha = 0 (of your bay's mount)
  rate_deg_s: null         # rate: constant platform rate, deg/s (0 for a standing scanner)
  capture: data/truck.cola         # the truck sweep (capture file)
  calibration: out/calibration.yaml  # written by pipelines/calibrate.yaml for this bay
  region_min: [-1.0, -0.5, -0.5]   # parking region of the bay in W, metres (min corner)
  region_max: [5.5, 15.5, 4.5]     # parking region of the bay in W, metres (max corner)
  time_offset_s: 0.0               # stamp -> beam 0 offset
  r_m: 0.0168                      # optical centre to rotation axis (paper: 16.8 mm)
  cab_toward: "-y"                 # which way trucks face in this bay (or detect)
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
    time_offset_s: ${time_offset_s}
    r_m: ${r_m}
    calibration: ${calibration}    # subtracts the range offset the calibration estimated
  transform:
    type: transform
    inputs: [deskew]
    calibration: ${calibration}
  # No `sor` stage: segment_bed finds surfaces as dense layers and bed_corners trims each fit,
  # so dust does not move the figures, and SOR would cost about as much as the rest of the
  # pipeline (README, "Speed").
  segment:
    type: segment_bed
    inputs: [transform]
    region_min: ${region_min}
    region_max: ${region_max}
    cab_toward: ${cab_toward}
    # The floor far from the scanner is sampled sparsely, so its connected patch can end up to
    # ~2 m short of a far wall (a long bed's rear board): search that far for the wall.
    wall_search_m: 2.0
  corners:
    type: bed_corners
    inputs: [segment]
    calibration: ${calibration}    # the sensor position for the beam-model fits
    # Wide defaults; every truck type narrows them (a wrong truck type is then an error).
    length_mm: [1000, 15000]
    width_mm: [1000, 3000]
    height_mm: [100, 1500]
    repark_omega_deg: 1.0
    # Boards whose inner face the sensor cannot see (it is outside them: the foam bed's left
    # board in this bay) or sees too sparsely (a board right under it) are measured at the
    # inner edge of their top strip.
    top_only_walls: true
  # Is the calibration still true? The ground around the truck must be W's z = 0: a scanner
  # knocked or moved, or a drifted range offset, warns and beyond a larger limit fails the
  # measurement ("recalibrate"). Its figures are the measurement's quality.ground_check.
  ground_check:
    type: ground_check
    inputs: [corners, transform]
    calibration: ${calibration}
    region_min: ${region_min}
    region_max: ${region_max}
