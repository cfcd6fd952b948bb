name: inspect
description: >
  The quickest look at a scanner recording: decode the capture (raw CoLa-A/CoLa-B stream or
  text log, sick_scan_xd .pcapng.json, pcap or pcapng; docs/sick-data.md), deskew every beam
  with its own platform angle, dump the cloud in frame R as LAS. The report carries the
  decode summary (device, channels, layers, echoes, telegrams by name, dropped, duplicates,
  counter gaps, drops by reason) and the deskew counts.
  Choose the platform angle's source with `angle_source` (docs/angle-source.md). The LAS
  goes into the run's --out directory (a relative dump path is inside it).
params:
  angle_source: auto       # how the platform angle is known: encoder_log | encoder_block | rate
                           # (auto: the first given of encoder, ticks_per_rev, rate_deg_s;
                           # docs/angle-source.md has an example of each)
  encoder: ""              # encoder_log: encoder log CSV (time_us,alpha_deg)
  ticks_per_rev: null      # encoder_block: ticks per platform revolution (of your bay's encoder)
  zero_ticks: null         # encoder_block: tick count at alpha = 0 (of your bay's mount)
  rate_deg_s: null         # rate: constant platform rate, deg/s (0 for a standing scanner)
  capture: data/capture.cola
  out_las: inspect.las     # inside --out; an absolute path goes where it says
  time_offset_s: 0.0       # stamp -> beam 0 offset
  r_m: 0.0168              # optical centre to rotation axis (paper: 16.8 mm)
  on_error: fail           # fail | skip
stages:
  decode:
    type: decode_sick
    file: ${capture}
    on_error: ${on_error}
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
    dump: ${out_las}
