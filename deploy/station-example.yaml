# An example station file: the bundled simulated bay (pipelines/scenes/bay-*.yaml), served by
# `bedscan emulate`, with the calibration `bedscan demo` writes. docs/station.md describes
# every key; paths are relative to this file. Try it (README, "Running a station"):
#   bedscan demo                                         # writes out/demo/calibration.yaml
#   bedscan simulate pipelines/scenes/bay-light-truck.yaml --out out/sim/light
#   bedscan emulate out/sim/light/capture.cola --listen 127.0.0.1:2111 &
#   bedscan station deploy/station-example.yaml
#   curl -X POST localhost:8080/measurements -d '{"truck_type": "light"}'
listen: 127.0.0.1:8080            # the HTTP API and the operator page (0.0.0.0:8080 for the bay's network)
scanner:
  address: 127.0.0.1:2111         # the scanner (here: bedscan emulate); HOST alone takes 2111 / 2112 by dialect
  dialect: cola-a
calibration: ../out/demo/calibration.yaml   # what pipelines/calibrate.yaml wrote for this bay
calibration_max_age_days: 180     # older: /health and every measurement warn
trucks:                           # truck type -> its pipeline
  light: ../pipelines/trucks/light.yaml
  heavy: ../pipelines/trucks/heavy.yaml
params:                           # this bay's params, as `bedscan run --set` takes them
  region_min: [-1.0, -0.5, -0.5]  # the parking region in W, metres
  region_max: [5.5, 15.5, 4.5]
  ticks_per_rev: 144000           # the platform encoder wired to the scanner
  zero_ticks: 4294990000
  r_m: 0.0168
sweep:
  until_alpha_deg: 89.0           # the sweep ends when the encoder reaches this platform angle
  stall_timeout_s: 2.0            # no telegram for this long: the measurement fails
  max_seconds: 60
# platform:                       # commands that start / stop the platform motor
#   start: { command: [/usr/local/bin/platform, start], timeout_s: 5 }
#   stop: { command: "/usr/local/bin/platform stop", timeout_s: 5 }
archive: ../out/station-archive   # one folder per measurement
# modbus:                         # a Modbus TCP server for the robot's PLC (docs/robot-interface.md)
#   listen: 0.0.0.0:5020
#   unit_id: 1
# opcua:                          # an OPC UA server for the robot's PLC (docs/robot-interface.md)
#   endpoint: opc.tcp://0.0.0.0:4840
#   users: { robot: { password_file: /etc/bedscan/opcua-robot.pass } }   # or password_env: NAME
#   security: [basic256sha256-sign-encrypt]
#   pki_dir: /var/lib/bedscan/opcua-pki   # own/, private/, trusted/ (allowed clients), rejected/
