# The python plugin's call overhead (plugins/python/bench/call_overhead.py runs it): a sweep
# decoded and deskewed, then segmented by a Python function that times itself (timed.py).
name: python-call-overhead
description: The cost of calling a Python segmenter, the function's own time aside.
params:
  capture: capture.cola
  ticks_per_rev: 144000        # the bench scene's encoder (bench-heavy-truck-25s.yaml)
  zero_ticks: 4294990000
  function: segment            # timed.py: segment, or segment_copying (copies every column)
  isolation: in_process        # or process
  timing_file: timing.txt      # the function appends its own time here, seconds
stages:
  decode:
    type: decode_sick
    file: ${capture}
  deskew:
    type: deskew
    inputs: [decode]
    angle_source: encoder_block
    ticks_per_rev: ${ticks_per_rev}
    zero_ticks: ${zero_ticks}
  segment:
    type: plugin
    name: python
    inputs: [deskew]
    isolation: ${isolation}
    script: ${pipeline_dir}/timed.py
    function: ${function}
    timing_file: ${timing_file}
