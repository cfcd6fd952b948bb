"""`import bedscan`: the bindings measure a simulated truck exactly as the `bedscan` command
does, raise its located errors as exceptions, and read and write LAS clouds as numpy arrays.

Run from the repository root after `pip install ./python` (the tests use its pipelines/);
the comparisons with the command need it built: BEDSCAN_BIN (default target/debug/bedscan).
"""

import json
import os
import subprocess
import warnings
from pathlib import Path

import numpy as np
import pytest

import bedscan

REPO = Path(__file__).resolve().parents[2]
PIPELINES = REPO / "pipelines"
SCENES = PIPELINES / "scenes"
BEDSCAN = Path(os.environ.get("BEDSCAN_BIN", REPO / "target" / "debug" / "bedscan"))
# The working directory of `import bedscan`: relative BEDSCAN_PLUGIN_PATH entries are from here.
START = Path.cwd()

# CI builds it: there a missing command is a failure, not a skip.
needs_cli = pytest.mark.skipif(
    not BEDSCAN.is_file() and not os.environ.get("CI"), reason=f"{BEDSCAN} not built (cargo build, or set BEDSCAN_BIN)"
)


def cli(*args):
    return subprocess.run([str(BEDSCAN), *map(str, args)], capture_output=True, text=True,
                          timeout=600)


def as_sets(params):
    return [a for k, v in params.items() for a in ("--set", f"{k}={v}")]


@pytest.fixture(scope="module")
def bay(tmp_path_factory):
    """A calibrated bay and a light truck's sweep in it, all through the bindings."""
    tmp = tmp_path_factory.mktemp("bay")
    bedscan.simulate(SCENES / "bay-calibration.yaml", tmp / "cal")
    calibration = tmp / "calibration.yaml"
    bedscan.run(PIPELINES / "calibrate.yaml",
                {**bedscan.sweep_params(tmp / "cal"), "calibration": calibration},
                out=tmp / "cal-out")
    truth = bedscan.simulate(SCENES / "bay-light-truck.yaml", tmp / "truck")
    params = {**bedscan.sweep_params(tmp / "truck"), "calibration": calibration}
    return tmp, truth, params


def test_simulate_returns_the_truth_it_writes(bay):
    tmp, truth, params = bay
    assert truth == json.loads((tmp / "truck" / "truth.json").read_text())
    # The light truck's scene has the platform angle in the telegrams' encoder block.
    assert params["ticks_per_rev"] == truth["encoder"]["ticks_per_rev"]
    assert params["capture"] == str(tmp / "truck" / "capture.cola")
    assert truth["bed"]["length_mm"] > 3000
    assert (tmp / "truck" / "capture.cola").stat().st_size > 0


def test_run_measures_the_truck_against_the_truth(bay):
    tmp, truth, params = bay
    report = bedscan.run(PIPELINES / "trucks" / "light.yaml", params, out=tmp / "py-out")
    m = bedscan.measurement(report)
    bed = truth["bed"]
    for key in ("length_mm", "width_mm", "height_mm"):
        assert abs(m[key] - bed[key]) < 10.0, (key, m[key], bed[key])
    assert abs(m["omega_deg"] - bed["omega_deg"]) < 0.2
    assert np.linalg.norm(np.subtract(m["a_mm"], bed["a_mm"])) < 15.0
    # The dict is report.json's content.
    written = json.loads((tmp / "py-out" / "report.json").read_text())
    assert written["stages"] == report["stages"]
    assert set(written) == set(report)


@needs_cli
def test_run_gives_the_same_measurement_as_the_command(bay):
    tmp, _, params = bay
    pipeline = PIPELINES / "trucks" / "light.yaml"
    py = bedscan.run(pipeline, params)
    done = cli("run", pipeline, *as_sets(params), "--out", tmp / "cli-out")
    assert done.returncode == 0, done.stderr
    cli_report = json.loads((tmp / "cli-out" / "report.json").read_text())
    assert bedscan.measurement(py) == bedscan.measurement(cli_report)
    assert py["params"] == cli_report["params"]
    assert [s["summary"] for s in py["stages"]] == [s["summary"] for s in cli_report["stages"]]


def test_run_without_out_writes_nothing(bay, tmp_path, monkeypatch):
    _, _, params = bay
    monkeypatch.chdir(tmp_path)
    bedscan.run(PIPELINES / "trucks" / "light.yaml", params)
    assert list(tmp_path.iterdir()) == []


def test_a_dump_reads_back_as_numpy(bay, tmp_path):
    _, _, params = bay
    dump = tmp_path / "segmented.las"
    report = bedscan.run(PIPELINES / "trucks" / "light.yaml",
                         {**params, "segment.dump": dump})
    segment = next(s for s in report["stages"] if s["id"] == "segment")
    cloud = bedscan.read_las(dump)
    assert cloud.frame == "W"
    assert len(cloud["x"]) == segment["points_out"] == segment["dump"]["points"]
    assert cloud["x"].dtype == np.float32 and cloud["label"].dtype == np.uint8
    # The segmenter labelled the floor (64) and the four boards (65-68; docs/python.md).
    assert {64, 65, 66, 67, 68} <= set(np.unique(cloud["label"]).tolist())
    cloud["x"][0] += 1.0  # writable: the arrays are the caller's


@pytest.mark.parametrize("isolation", ["process", "in_process"])
def test_the_python_plugin_runs_from_python(bay, monkeypatch, isolation):
    """A plugin stage in `bedscan.run`: `isolation: process` (the default) starts this
    interpreter as the plugin's worker; `in_process` runs the python plugin inside it."""
    plugin_dir = Path(os.environ.get("BEDSCAN_PLUGIN_PATH", BEDSCAN.parent))
    if not (plugin_dir / "libbedscan_python.so").is_file() and not os.environ.get("CI"):
        pytest.skip(f"the python plugin is not built in {plugin_dir} (docs/python.md)")
    monkeypatch.setenv("BEDSCAN_PLUGIN_PATH", str(plugin_dir))
    _, truth, params = bay
    example = REPO / "plugins" / "python" / "examples" / "height_bands.py"
    report = bedscan.run(PIPELINES / "trucks" / "light.yaml", {
        **params, "segment.type": "plugin", "segment.name": "python",
        "segment.script": example, "segment.isolation": isolation})
    segment = next(s for s in report["stages"] if s["id"] == "segment")
    assert segment["type"] == "plugin"
    m = bedscan.measurement(report)
    for key in ("length_mm", "width_mm", "height_mm"):
        assert abs(m[key] - truth["bed"][key]) < 10.0, (key, m[key])


@needs_cli
@pytest.mark.parametrize("bad", [
    "no_such_param=1",
    "segment.floor_band=0.05",
    "capture=/nonexistent/truck.cola",
])
def test_errors_carry_the_command_s_message(bay, tmp_path, bad):
    pipeline = PIPELINES / "trucks" / "light.yaml"
    _, _, params = bay
    sets = [f"{k}={v}" for k, v in params.items()] + [bad]
    done = cli("run", pipeline, *[a for s in sets for a in ("--set", s)], "--out", tmp_path / "out")
    assert done.returncode in (1, 2)
    expected = bedscan.PipelineError if done.returncode == 2 else bedscan.RunError
    with pytest.raises(expected) as raised:
        bedscan.run(pipeline, sets=sets)
    stderr = [line for line in done.stderr.splitlines() if not line.startswith("warning:")]
    assert str(raised.value) == "\n".join(stderr)
    assert isinstance(raised.value, bedscan.BedscanError)


def test_a_yaml_error_names_file_line_and_column(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\nstages:\n  decode:\n    type: decode_sick\n    file: [unclosed\n")
    with pytest.raises(bedscan.PipelineError, match=r"bad\.yaml:\d+:\d+"):
        bedscan.run(bad)


def test_a_failing_stage_names_the_stage(bay):
    _, _, params = bay
    with pytest.raises(bedscan.RunError, match=r"stage `decode` \(decode_sick"):
        bedscan.run(PIPELINES / "trucks" / "light.yaml",
                    {**params, "capture": "/nonexistent/truck.cola"})


def test_params_keep_python_types(bay, tmp_path):
    """A str stays a string ("1" is not the number 1), lists stay lists."""
    _, _, params = bay
    report = bedscan.run(PIPELINES / "trucks" / "light.yaml",
                         {**params, "region_min": (-1.0, -0.5, -0.5), "cab_toward": "-y"})
    assert report["params"]["region_min"] == [-1.0, -0.5, -0.5]
    assert report["params"]["calibration"] == str(params["calibration"])
    with pytest.raises(bedscan.PipelineError, match="region_min"):
        bedscan.run(PIPELINES / "trucks" / "light.yaml", {"region_min": float("nan")})


def test_validate_checks_without_reading_data():
    assert isinstance(bedscan.validate(PIPELINES / "trucks" / "light.yaml"), list)
    with pytest.raises(bedscan.PipelineError, match="did you mean"):
        bedscan.validate(PIPELINES / "trucks" / "light.yaml", {"segment.floor_band": 1})


def random_cloud(n, rng):
    return {
        "x": rng.uniform(-20, 20, n).astype(np.float32),
        "y": rng.uniform(0, 30, n).astype(np.float32),
        "z": rng.uniform(-1, 5, n).astype(np.float32),
        "intensity": rng.integers(0, 65535, n, dtype=np.uint16),
        "time_s": rng.uniform(0, 3600, n),
        "alpha_deg": rng.uniform(0, 180, n).astype(np.float32),
        "beam_angle_deg": rng.uniform(-45, 225, n).astype(np.float32),
        "range_m": rng.uniform(0, 40, n).astype(np.float32),
        "scan_index": rng.integers(0, 10_000, n, dtype=np.uint32),
        "beam_index": rng.integers(0, 1141, n, dtype=np.uint16),
        "label": rng.integers(0, 8, n, dtype=np.uint8),
        "plane_id": rng.integers(0, 20, n, dtype=np.uint16),
    }


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_write_then_read_las_round_trips_every_column(tmp_path, suffix):
    cloud = random_cloud(5000, np.random.default_rng(7))
    path = tmp_path / ("cloud" + suffix)
    bedscan.write_las(path, cloud, frame="W")
    back = bedscan.read_las(path)
    assert back.frame == "W"
    assert set(back) == set(cloud)
    for axis in "xyz":  # stored with a 0.1 mm scale
        np.testing.assert_allclose(back[axis], cloud[axis], atol=0.6e-4, rtol=0)
    for name in cloud:
        assert back[name].dtype == bedscan.COLUMNS[name]
        if name not in "xyz":
            np.testing.assert_array_equal(back[name], cloud[name], err_msg=name)


def test_write_las_casts_and_takes_the_cloud_s_frame(tmp_path):
    cloud = bedscan.Cloud({"x": [0.0, 1.0], "y": [2, 3], "z": np.zeros(2), "label": [1, 2]},
                          frame="R")
    bedscan.write_las(tmp_path / "c.las", cloud)
    back = bedscan.read_las(tmp_path / "c.las")
    assert back.frame == "R"
    np.testing.assert_array_equal(back["label"], [1, 2])
    np.testing.assert_allclose(back["y"], [2, 3])


@pytest.mark.parametrize("change,message", [
    (lambda c: c.pop("z"), "no `z` column"),
    (lambda c: c.update(y=c["y"][:-1]), r"column `y`: 9 values for a cloud of 10 points"),
    (lambda c: c.update(colour=c["x"]), r"unknown column\(s\) 'colour'"),
    (lambda c: c.update(label=np.full(10, 300)), r"column `label`: value 300 at point 0"),
    (lambda c: c.update(label=np.full(10, 1.5)), r"column `label`: dtype float64"),
    (lambda c: c.update(x=np.full(10, np.nan)), r"column `x`: nan at point 0"),
    (lambda c: c.update(z=np.zeros((10, 2))), r"column `z`: 2-dimensional"),
])
def test_write_las_says_what_is_wrong_and_writes_nothing(tmp_path, change, message):
    cloud = random_cloud(10, np.random.default_rng(1))
    change(cloud)
    path = tmp_path / "c.las"
    with pytest.raises(bedscan.LasError, match=message):
        bedscan.write_las(path, cloud)
    assert list(tmp_path.iterdir()) == []


def test_read_las_names_the_file(tmp_path):
    with pytest.raises(bedscan.LasError, match="missing.las"):
        bedscan.read_las(tmp_path / "missing.las")
    junk = tmp_path / "junk.las"
    junk.write_bytes(b"not a LAS file")
    with pytest.raises(bedscan.LasError, match="junk.las"):
        bedscan.read_las(junk)


def test_a_bad_scene_names_file_and_line(tmp_path):
    scene = tmp_path / "scene.yaml"
    text = (SCENES / "bay-light-truck.yaml").read_text()
    scene.write_text(text.replace("  r_m: 0.0168", "  r_m: 0.0168\n  typo: 1", 1))
    line = scene.read_text().splitlines().index("  typo: 1") + 1
    with pytest.raises(bedscan.SceneError, match=rf"scene\.yaml:{line}:.*typo"):
        bedscan.simulate(scene, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_evaluate_measures_a_scene_against_the_truth(monkeypatch):
    monkeypatch.chdir(REPO)
    evaluation = bedscan.evaluate(count=1, trucks=["light"], calibration="truth")
    [builtin] = evaluation["segmenters"]
    assert builtin["segmenter"] == "builtin"
    assert builtin["summary"]["scenes"] == 1 and builtin["summary"]["failed"] == 0
    with pytest.raises(bedscan.EvaluateError, match="calibration"):
        bedscan.evaluate(count=1, calibration="guess")
    with pytest.raises(bedscan.EvaluateError, match="bus"):
        bedscan.evaluate(count=1, trucks=["bus"])
    with pytest.raises(bedscan.EvaluateError, match="no_such_key"):
        bedscan.evaluate(count=1, trucks=["light"], scene_sets=["no_such_key=1"])


def test_evaluate_compares_a_python_segmenter_with_the_builtin(monkeypatch):
    """`segmenters=["builtin", "python:SCRIPT"]` (the command's `--segmenter
    builtin,python:SCRIPT`): both measure the same simulated scene against its truth."""
    plugin_dir = Path(os.environ.get("BEDSCAN_PLUGIN_PATH", BEDSCAN.parent))
    if not (plugin_dir / "libbedscan_python.so").is_file() and not os.environ.get("CI"):
        pytest.skip(f"the python plugin is not built in {plugin_dir} (docs/python.md)")
    monkeypatch.setenv("BEDSCAN_PLUGIN_PATH", str(plugin_dir))
    monkeypatch.chdir(REPO)
    example = "plugins/python/examples/height_bands.py"
    evaluation = bedscan.evaluate(count=1, trucks=["light"], calibration="truth",
                                  segmenters=["builtin", f"python:{example}"])
    names = [s["segmenter"] for s in evaluation["segmenters"]]
    assert names == ["builtin", f"python:{example}"]
    for seg in evaluation["segmenters"]:
        assert seg["summary"]["scenes"] == 1 and seg["summary"]["failed"] == 0, seg
    with pytest.raises(bedscan.EvaluateError, match="script nowhere.py"):
        bedscan.evaluate(count=1, segmenters=["python:nowhere.py"])


def test_a_relative_plugin_path_is_from_the_directory_of_the_import(tmp_path, monkeypatch):
    """A relative BEDSCAN_PLUGIN_PATH entry is taken from the working directory `import
    bedscan` ran in, so that a later os.chdir does not lose the plugins (it did: "no plugin
    named `python`" on some runs of these tests, which change directory)."""
    plugin_dir = (START / os.environ.get("BEDSCAN_PLUGIN_PATH", BEDSCAN.parent)).resolve()
    example = REPO / "plugins" / "python" / "examples" / "height_bands.py"
    # The bands plugin (.ci/run builds it with the workspace), else the python plugin.
    plugins = [(name, options) for name, options in (
        ("bands", {}), ("python", {"segment.script": example}))
        if (plugin_dir / f"libbedscan_{name}.so").is_file()]
    if not plugins and not os.environ.get("CI"):
        pytest.skip(f"no plugin built in {plugin_dir} (cargo build -p bedscan-plugin-bands)")
    name, options = (plugins or [("bands", {})])[0]
    monkeypatch.setenv("BEDSCAN_PLUGIN_PATH", os.path.relpath(plugin_dir, START))
    monkeypatch.chdir(tmp_path)
    plugin = {"segment.type": "plugin", "segment.name": name, **options}
    bedscan.validate(PIPELINES / "trucks" / "light.yaml", plugin)
    # Not found: the error lists the directories searched, the relative one made absolute.
    monkeypatch.setenv("BEDSCAN_PLUGIN_PATH", "no/such/dir")
    with pytest.raises(bedscan.PipelineError, match=f"no plugin named `{name}`.*{START / 'no/such/dir'}"):
        bedscan.validate(PIPELINES / "trucks" / "light.yaml", plugin)


def test_evaluate_s_calibration_source_is_checked():
    """The command's `--calibration` and this keyword share one parser and one message."""
    with pytest.raises(bedscan.EvaluateError,
                       match=r'^calibration "guess": use "pipeline" \(.*\) or "truth" \('):
        bedscan.evaluate(count=1, calibration="guess")
    with pytest.raises(bedscan.EvaluateError, match=r"^sigma_mm nan: give a finite number"):
        bedscan.evaluate(count=1, sigma_mm=float("nan"))
    with pytest.raises(bedscan.EvaluateError, match=r"^count -1: give a whole number"):
        bedscan.evaluate(count=-1)


def test_warnings_are_python_warnings(bay, tmp_path):
    """A plan warning (a stage whose output nobody uses) reaches Python as a BedscanWarning
    and lands in the report's `warnings`."""
    _, _, params = bay
    pipeline = tmp_path / "dangling.yaml"
    pipeline.write_text(
        f"name: dangling\nstages:\n  decode:\n    type: decode_sick\n"
        f"    file: {params['capture']}\n")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        report = bedscan.run(pipeline)
    assert len(caught) == 1 and caught[0].category is bedscan.BedscanWarning
    assert "not used by any stage" in str(caught[0].message)
    assert report["warnings"] == [str(caught[0].message)]
