name: calibrate
description: >
  Three-plane "321" calibration: decode a calibration sweep of the ground and two
  hung boards, deskew it into frame R (WITHOUT any range-offset correction: the offset is
  estimated here), drop outliers, find the planes, and write the calibration file that every
  truck pipeline's transform stage reads (world_from_rotation, range_offset_m, diagnostics).
params:
  angle_source: auto       # how the platform angle is known: encoder_log | encoder_block | rate
                           # (auto: the first given of encoder, ticks_per_rev, rate_deg_s;
                           # docs/angle-source.md has an example of each)
  encoder: ""              # encoder_log: encoder log CSV (time_us,alpha_deg)
  ticks_per_rev: null      # encoder_block: ticks per platform revolution (of your bay's encoder)
  zero_ticks: null         # encoder_block: tick count at alpha = 0 (of your bay's mount)
  rate_deg_s: null         # rate: constant platform rate, deg/s (0 for a standing scanner)
  capture: data/calibration.cola   # the calibration sweep (capture file)
  calibration: out/calibration.yaml
  time_offset_s: 0.0       # stamp -> beam 0 offset
  r_m: 0.0168              # optical centre to rotation axis (paper: 16.8 mm)
  min_plane_points: 500    # fewest points a board must have (depends on its distance and the sweep)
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
    range_offset_m: 0.0    # raw ranges: calibrate_321 estimates the offset itself
  # A bay shows other large planes (a gantry's underside, pillars, walls, a parked truck,
  # spare boards): RANSAC takes up to max_planes of them and calibrate_321 picks the ground and
  # the two boards by their geometry, naming every plane it rejects and why. When it cannot
  # tell, its error lists the planes; a crop to the target then helps:
  #   crop: { type: crop, inputs: [dust], ... }
  #   sor: { inputs: [crop] }
  # Dust, rain, insects: a return well in front of both neighbouring beams of its scan. Near
  # the scanner dust is dense (every beam passes there), so sor keeps it, and each scan's dust
  # lies in that scan's plane: RANSAC would find slabs of it that cut the boards apart.
  dust:
    type: dust_filter
    inputs: [deskew]
  sor:
    type: sor
    inputs: [dust]
  planes:
    type: ransac_planes
    inputs: [sor]
    # The search band; each plane's inliers are then 3.5 of its own noise sigmas, measured on
    # it (a dark or distant board is noisier than 12 mm): the band follows the sweep.
    distance_threshold: 0.04
    threshold_sigmas: 3.5
    max_planes: 20             # ground + two boards + whatever else large is in view
    min_planes: 3
    min_inliers: ${min_plane_points}
    max_iterations: 5000
    confidence: 0.999
    seed: 1
  calibrate:
    type: calibrate_321
    inputs: [planes]
    output: ${calibration}
    # Range error = offset + slope x (beam angle - 90 deg), both estimated from this sweep
    # (the ground spans the whole fan) and subtracted by every truck pipeline's deskew.
    estimate_range_slope: true
    # The calibration checks its own 1-sigma (defaults: max_axis_sigma_deg 0.01,
    # max_origin_sigma_mm 1.0). A target too small, too far or swept too fast gets a warning in
    # the log and in the file's diagnostics.warnings, naming the plane to blame; to refuse it:
    #   weak_target: fail
    # Hints are optional: without them the ground is the plane normal to the rotation axis and
    # the right-hand rule orders the two boards. Give both to pin the boards explicitly:
    #   board_x_hint: [1, 0, 0]
    #   board_y_hint: [0, 1, 0]
