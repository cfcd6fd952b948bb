"""Measure a simulated light truck from Python and compare with the simulator's truth.

    python python/examples/measure_a_truck.py [WORK_DIR]     # from the repository root

Simulates a calibration sweep and a truck sweep of the bundled bay, calibrates the bay with
pipelines/calibrate.yaml, measures the truck with pipelines/trucks/light.yaml, prints each
figure against the truth and the segmented cloud's label counts (read back with numpy).
"""

import sys
import tempfile
from pathlib import Path

import numpy as np

import bedscan

PIPELINES = Path("pipelines")


def main(work: Path) -> None:
    bedscan.simulate(PIPELINES / "scenes" / "bay-calibration.yaml", work / "cal")
    calibration = work / "calibration.yaml"
    bedscan.run(PIPELINES / "calibrate.yaml",
                {**bedscan.sweep_params(work / "cal"), "calibration": calibration})

    truth = bedscan.simulate(PIPELINES / "scenes" / "bay-light-truck.yaml", work / "truck")
    report = bedscan.run(PIPELINES / "trucks" / "light.yaml",
                         {**bedscan.sweep_params(work / "truck"), "calibration": calibration,
                          "segment.dump": work / "segmented.las"},
                         out=work / "out")
    m, bed = bedscan.measurement(report), truth["bed"]
    for key in ("length_mm", "width_mm", "height_mm", "omega_deg"):
        print(f"{key:10} measured {m[key]:10.3f}  true {bed[key]:10.3f}  "
              f"error {m[key] - bed[key]:+.3f}")
    a_error = np.linalg.norm(np.subtract(m["a_mm"], bed["a_mm"]))
    print(f"corner A   error {a_error:.2f} mm (distance)")

    cloud = bedscan.read_las(work / "segmented.las")
    labels, counts = np.unique(cloud["label"], return_counts=True)
    print(f"segmented cloud: {len(cloud['x'])} points in frame {cloud.frame}; labels",
          dict(zip(labels.tolist(), counts.tolist())))


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp()))
