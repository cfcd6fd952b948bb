name: bench-sor
description: >
  The peers' SOR benchmark (scripts/peers/peers.py) through the engine: read a
  LAS file, statistical outlier removal with PCL's semantics (k = 16 neighbours without the
  point itself, sample std, std_ratio 1.0), write the inliers. `bedscan run` prints the
  stage's wall time; report.json has the counts. See docs/benchmarks.md.
params:
  cloud: cloud.las
  out_las: sor.las
  k: 16
  std_ratio: 1.0
stages:
  read:
    type: read_las
    file: ${cloud}
  sor:
    type: sor
    inputs: [read]
    k: ${k}
    std_ratio: ${std_ratio}
    dump: ${out_las}
