name: inspect
description: >
  The quickest look at a scanner recording: decode the capture (raw CoLa-A/CoLa-B stream or
  text log, sick_scan_xd .pcapng.json, pcap or pcapng; docs/sick-data.md), deskew every beam
  with its own platform angle, dump the cloud in frame R as LAS. The report carries the
  decode summary (device, channels, layers, echoes, telegrams by name, dropped, duplicates,
  counter gaps, drops by reason) and the deskew counts.
  The platform angle comes from `encoder` (CSV time_us,alpha_deg) if given, else from the
  telegram encoder block if `ticks_per_rev` is set, else from the constant `rate_deg_s`.
params:
  capture: data/capture.cola
  encoder: ""              # encoder log CSV; empty: telegram encoder block or constant rate
  out_las: out/inspect.las
  ticks_per_rev: null      # telegram encoder block: ticks per platform revolution
  zero_ticks: 0            # telegram encoder block: ticks at alpha = 0
  rate_deg_s: null         # constant platform rate (0 for a standing scanner)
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
    encoder_log: ${encoder}
    ticks_per_rev: ${ticks_per_rev}
    zero_ticks: ${zero_ticks}
    rate_deg_s: ${rate_deg_s}
    time_offset_s: ${time_offset_s}
    r_m: ${r_m}
    dump: ${out_las}
