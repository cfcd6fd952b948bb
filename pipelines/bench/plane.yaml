name: bench-plane
description: >
  The peers' plane benchmark (scripts/peers/peers.py) through the engine: read a
  LAS file, one RANSAC plane at 0.02 m with 1000 hypotheses forced (confidence 1), write the
  cloud with its plane ids. `bedscan run` prints the stage's wall time; report.json has the
  plane and its inlier count. See docs/benchmarks.md.
params:
  cloud: cloud.las
  out_las: plane.las
  threshold: 0.02
  iterations: 1000
stages:
  read:
    type: read_las
    file: ${cloud}
  plane:
    type: ransac_planes
    inputs: [read]
    max_planes: 1
    distance_threshold: ${threshold}
    max_iterations: ${iterations}
    confidence: 1.0
    dump: ${out_las}
