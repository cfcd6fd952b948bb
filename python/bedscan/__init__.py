"""bedscan from Python: measure a truck's cargo bed with bedscan's pipelines, read and write
its LAS clouds as numpy arrays, simulate sweeps with exact ground truth and evaluate against it.

The functions call the same Rust code as the ``bedscan`` command, in this process (the GIL is
released while they work): ``run`` is ``bedscan run``, ``simulate`` is ``bedscan simulate``,
``evaluate`` is ``bedscan evaluate --json``. Their errors are exceptions carrying the messages
the command prints (file:line:column, stage, option, what to do). See docs/python.md.
"""

from __future__ import annotations

import json
import math
import operator
import os
import warnings
from typing import Any, Iterable, Mapping, Optional, Sequence, Union

import numpy as np

from . import _native
from ._native import (
    BedscanError,
    EvaluateError,
    LasError,
    PipelineError,
    RunError,
    SceneError,
)

__all__ = [
    "run",
    "validate",
    "measurement",
    "read_las",
    "write_las",
    "Cloud",
    "COLUMNS",
    "simulate",
    "sweep_params",
    "evaluate",
    "evaluate_calibration",
    "BedscanError",
    "PipelineError",
    "RunError",
    "SceneError",
    "LasError",
    "EvaluateError",
    "BedscanWarning",
]

PathArg = Union[str, "os.PathLike[str]"]

#: The columns a cloud may have and their dtypes (``x``, ``y``, ``z`` always exist).
COLUMNS: dict[str, np.dtype] = {
    "x": np.dtype(np.float32),
    "y": np.dtype(np.float32),
    "z": np.dtype(np.float32),
    "intensity": np.dtype(np.uint16),
    "time_s": np.dtype(np.float64),
    "alpha_deg": np.dtype(np.float32),
    "beam_angle_deg": np.dtype(np.float32),
    "range_m": np.dtype(np.float32),
    "scan_index": np.dtype(np.uint32),
    "beam_index": np.dtype(np.uint16),
    "label": np.dtype(np.uint8),
    "plane_id": np.dtype(np.uint16),
}

_FRAMES = ("L", "R", "W", "?")


class BedscanWarning(UserWarning):
    """A warning of a pipeline or a stage (as ``bedscan run`` prints ``warning: ...``): the
    run went through, but a result may be wrong. They are also in the report's ``warnings``."""


class Cloud(dict):
    """A point cloud: a dict of one-dimensional numpy arrays, one per column (see
    :data:`COLUMNS`), plus :attr:`frame`, the coordinate frame (``"L"`` LiDAR, ``"R"`` rotation
    centre, ``"W"`` loading/world frame, ``"?"`` unknown; see docs/frames.md)."""

    def __init__(self, columns: Mapping[str, np.ndarray] = (), frame: str = "?"):
        super().__init__(columns)
        self.frame = frame

    def __repr__(self) -> str:
        n = len(self["x"]) if "x" in self else 0
        return f"Cloud({n} points in frame {self.frame}, columns {list(self)})"


def _set_text(key: str, value: Any) -> str:
    """``key=value`` for ``--set``: the value as YAML flow (JSON is YAML), so a Python str
    stays a string, numbers stay numbers and lists stay lists."""
    if not isinstance(key, str) or not key or "=" in key:
        raise PipelineError(f"params: key {key!r}: give a param name or `stage.option`")
    if isinstance(value, os.PathLike):
        value = os.fspath(value)
    if isinstance(value, np.generic):
        value = value.item()
    elif isinstance(value, np.ndarray):
        value = value.tolist()
    elif isinstance(value, tuple):
        value = list(value)
    try:
        text = json.dumps(value, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise PipelineError(
            f"params: `{key}` = {value!r}: give a str, number, bool, None, list or dict "
            f"of those (finite numbers) ({e})"
        ) from None
    return f"{key}={text}"


def _sets(params: Optional[Mapping[str, Any]], sets: Iterable[str]) -> list[str]:
    out = [_set_text(k, v) for k, v in (params or {}).items()]
    for s in sets:
        if not isinstance(s, str):
            raise PipelineError(f"sets: {s!r}: each is a `name=value` string as for --set")
        out.append(s)
    return out


def _warn(messages: Iterable[str]) -> None:
    for m in messages:
        warnings.warn(m, BedscanWarning, stacklevel=3)


def run(
    pipeline: PathArg,
    params: Optional[Mapping[str, Any]] = None,
    out: Optional[PathArg] = None,
    *,
    sets: Sequence[str] = (),
    threads: Optional[int] = None,
) -> dict:
    """Run a pipeline file, like ``bedscan run PIPELINE --set k=v ... --out OUT``.

    ``params`` maps a param (``capture``) or one stage option (``segment.floor_band_m``) to
    its value; ``sets`` takes ``--set`` strings as they are. With ``out`` the report is also
    written to ``out/report.json``, with every dump, all at once or not at all.

    Returns the report: the dict ``report.json`` holds (``pipeline``, ``params``, ``stages``
    with each stage's ``summary`` and the measuring stage's ``measurement``, ``warnings``...).
    Each warning is also issued as a :class:`BedscanWarning`.

    Raises :class:`PipelineError` for an invalid pipeline or param (file:line:column),
    :class:`RunError` when a stage fails (the stage, its type and where it is defined).
    """
    text = _native.run(pipeline, _sets(params, sets), out, threads)
    report = json.loads(text)
    _warn(report.get("warnings", []))
    return report


def validate(
    pipeline: PathArg,
    params: Optional[Mapping[str, Any]] = None,
    *,
    sets: Sequence[str] = (),
) -> list[str]:
    """Check a pipeline file like ``bedscan validate`` (stage types, options, inputs, plugins
    and Python scripts loaded; no data read). Returns its warnings; raises
    :class:`PipelineError` with every problem found."""
    found = _native.validate(pipeline, _sets(params, sets))
    _warn(found)
    return found


def measurement(report: Mapping[str, Any]) -> Optional[dict]:
    """The measurement of a report from :func:`run` (the first stage that has one:
    ``a_mm``..``d_mm``, ``length_mm``, ``width_mm``, ``height_mm``, ``omega_deg``, their
    ``sigma``...), or None when no stage measured."""
    for stage in report.get("stages", []):
        if stage.get("measurement"):
            return stage["measurement"]
    return None


def read_las(path: PathArg) -> Cloud:
    """Read a LAS/LAZ file (bedscan's dumps or any LAS 1.x) into a :class:`Cloud`: the
    columns the file has as writable numpy arrays of the dtypes in :data:`COLUMNS`, and its
    frame (``"?"`` for a file bedscan did not write)."""
    frame, columns = _native.read_las(path)
    return Cloud({name: np.frombuffer(data, dtype=dtype) for name, dtype, data in columns}, frame)


def _column_bytes(name: str, values: Any, n: Optional[int]) -> tuple[bytes, int]:
    dtype = COLUMNS[name]
    array = np.asarray(values)
    if array.ndim != 1:
        raise LasError(f"column `{name}`: {array.ndim}-dimensional, give one value per point")
    if n is not None and len(array) != n:
        raise LasError(f"column `{name}`: {len(array)} values for a cloud of {n} points (x)")
    if dtype.kind == "f":
        if array.dtype.kind not in "fiu":
            raise LasError(f"column `{name}`: dtype {array.dtype}, give numbers ({dtype})")
    else:
        if array.dtype.kind not in "iu":
            raise LasError(
                f"column `{name}`: dtype {array.dtype}, give integers ({dtype})"
            )
        if len(array):
            lo, hi = int(array.min()), int(array.max())
            info = np.iinfo(dtype)
            if lo < info.min or hi > info.max:
                bad = int(np.argmax((array < info.min) | (array > info.max)))
                raise LasError(
                    f"column `{name}`: value {int(array[bad])} at point {bad} does not fit "
                    f"{dtype} ({info.min}..{info.max})"
                )
    return np.ascontiguousarray(array, dtype=dtype).tobytes(), len(array)


def write_las(path: PathArg, cloud: Mapping[str, Any], frame: Optional[str] = None) -> None:
    """Write a cloud to a LAS 1.4 file (``.laz``: compressed), as bedscan's dumps are:
    ``x``, ``y``, ``z`` required, any other column of :data:`COLUMNS` optional (extra bytes
    besides intensity, GPS time, classification = label). The file appears whole or not at all.

    ``cloud`` is a :class:`Cloud` or any mapping of column names to array-likes (cast to the
    column's dtype; integers must fit). ``frame`` (``"L"``, ``"R"``, ``"W"``, ``"?"``) defaults
    to the cloud's own. Raises :class:`LasError` naming the column or the file."""
    if not isinstance(cloud, Mapping):
        raise LasError(f"cloud: a {type(cloud).__name__}, give a dict of numpy arrays")
    unknown = [k for k in cloud if k not in COLUMNS]
    if unknown:
        raise LasError(
            f"unknown column(s) {', '.join(map(repr, unknown))}: the columns are "
            f"{', '.join(COLUMNS)}"
        )
    for axis in ("x", "y", "z"):
        if axis not in cloud:
            raise LasError(f"the cloud has no `{axis}` column")
    if frame is None:
        frame = getattr(cloud, "frame", "?")
    if frame not in _FRAMES:
        raise LasError(f"frame {frame!r}: use one of {', '.join(_FRAMES)}")
    columns: dict[str, bytes] = {}
    x, n = _column_bytes("x", cloud["x"], None)
    columns["x"] = x
    for name, values in cloud.items():
        if name != "x":
            columns[name] = _column_bytes(name, values, n)[0]
    for name in ("x", "y", "z"):
        if COLUMNS[name].kind == "f":
            values = np.frombuffer(columns[name], dtype=COLUMNS[name])
            if not np.isfinite(values).all():
                bad = int(np.argmax(~np.isfinite(values)))
                raise LasError(f"column `{name}`: {values[bad]} at point {bad}: coordinates must be finite")
    _native.write_las(path, frame, n, columns)


def simulate(scene: PathArg, out: PathArg, seed: Optional[int] = None) -> dict:
    """Simulate one sweep of a scene file (see pipelines/scenes/) into the directory ``out``,
    like ``bedscan simulate SCENE --out OUT [--seed SEED]``: ``capture.cola``, ``encoder.csv``
    (when the platform angle is not in the telegrams), ``truth.json``, ``beam_labels.u8``,
    ``scene.yaml``. Returns the truth (truth.json's content: the bed's true corners and
    figures, sensor and encoder facts). Raises :class:`SceneError`."""
    return json.loads(_native.simulate(scene, out, seed))


def sweep_params(sweep: PathArg) -> dict:
    """The params a truck or calibration pipeline needs for a sweep :func:`simulate` wrote to
    the directory ``sweep``: ``capture``, and what a user reads off the hardware, as
    ``bedscan demo`` passes it (truth.json records it): ``encoder`` (when the platform angle is
    in a separate log), ``ticks_per_rev`` and ``zero_ticks`` (when it is in the telegrams),
    ``r_m`` and ``time_offset_s``. Add ``calibration`` and pass them to :func:`run`."""
    sweep = os.fspath(sweep)
    with open(os.path.join(sweep, "truth.json"), encoding="utf-8") as f:
        truth = json.load(f)
    params: dict[str, Any] = {
        "capture": os.path.join(sweep, "capture.cola"),
        "r_m": truth["sensor"]["r_m"],
        "time_offset_s": truth["sensor"]["time_offset_s"],
    }
    encoder = truth["encoder"]
    if encoder.get("file"):
        params["encoder"] = os.path.join(sweep, encoder["file"])
    for key in ("ticks_per_rev", "zero_ticks"):
        if encoder.get(key) is not None:
            params[key] = encoder[key]
    return params


def _finite(name: str, value: Any) -> float:
    """``value`` as a float for the evaluation's options (JSON has no NaN), or an error naming it."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = math.nan
    if not math.isfinite(number):
        raise EvaluateError(f"{name} {value!r}: give a finite number")
    return number


def _whole(name: str, value: Any) -> int:
    """``value`` as an int of 0 or more (numpy integers too), or an error naming it."""
    try:
        number = operator.index(value)
    except TypeError:
        number = -1
    if number < 0:
        raise EvaluateError(f"{name} {value!r}: give a whole number, 0 or more")
    return number


def evaluate(
    count: int = 20,
    seed: int = 1,
    trucks: Sequence[str] = ("light", "heavy", "foam_bed"),
    *,
    bias_mm: float = 0.0,
    sigma_mm: float = 12.0,
    dust_percent: float = 1.0,
    max_yaw_deg: float = 5.0,
    calibration: str = "pipeline",
    pipelines: PathArg = "pipelines",
    segmenters: Sequence[str] = ("builtin",),
    sets: Sequence[str] = (),
    scene_sets: Sequence[str] = (),
    plugin_sets: Sequence[str] = (),
    work: Optional[PathArg] = None,
) -> dict:
    """Simulate ``count`` truck scenes (types cycled, placement randomised from ``seed``),
    calibrate the bay and measure each truck with every segmenter, against the truth: what
    ``bedscan evaluate --json`` prints (per-scene errors and a summary per segmenter).

    ``calibration`` is ``"pipeline"`` (a simulated calibration sweep through
    calibrate.yaml) or ``"truth"`` (the simulator's transform). ``segmenters`` are
    ``"builtin"`` and plugin names (found in BEDSCAN_PLUGIN_PATH), e.g. ``"bands"``.
    ``pipelines`` is the repository's pipelines directory. ``sets`` are ``--set`` strings for
    the truck pipelines, ``scene_sets`` ``--scene-set`` ones for every simulated sweep
    (``"beam.footprint=spot"``), ``plugin_sets`` for the plugin segmenters only. ``work``
    keeps the recordings.
    Raises :class:`EvaluateError` when the evaluation cannot be set up; a scene that gives
    no result is counted in the summary's ``failed``."""
    bias_mm, sigma_mm, dust_percent, max_yaw_deg = (
        _finite(name, value) for name, value in (
            ("bias_mm", bias_mm), ("sigma_mm", sigma_mm), ("dust_percent", dust_percent),
            ("max_yaw_deg", max_yaw_deg)))
    count, seed = _whole("count", count), _whole("seed", seed)
    request = dict(
        count=count, seed=seed, trucks=list(trucks), bias_mm=bias_mm, sigma_mm=sigma_mm,
        dust_percent=dust_percent, max_yaw_deg=max_yaw_deg, calibration=calibration,
        pipelines=os.fspath(pipelines), segmenters=list(segmenters), sets=list(sets),
        scene_sets=list(scene_sets), plugin_sets=list(plugin_sets),
    )
    return json.loads(_native.evaluate(json.dumps(request),
                                       None if work is None else os.fspath(work)))


def evaluate_calibration(
    seeds: int = 5,
    *,
    bias_mm: float = 20.0,
    bias_slope_mm_per_deg: float = 0.0,
    sigma_mm: float = 12.0,
    dust_percent: float = 1.0,
    scene: PathArg = "pipelines/scenes/bay-calibration.yaml",
    pipeline: PathArg = "pipelines/calibrate.yaml",
    random_bays: bool = False,
    sets: Sequence[str] = (),
    work: Optional[PathArg] = None,
) -> dict:
    """The calibration pipeline alone over seeds 1..``seeds`` x both scanner modes x range
    bias 0 and ``bias_mm``, errors against the truth next to the reported 1-sigma: what
    ``bedscan evaluate --calibration-accuracy --json`` prints. Raises :class:`EvaluateError`."""
    if not math.isfinite(bias_mm):
        raise EvaluateError(f"bias_mm {bias_mm}: give a finite number of millimetres")
    args = dict(
        scene=os.fspath(scene), pipeline=os.fspath(pipeline), seeds=seeds, bias_mm=bias_mm,
        bias_slope_mm_per_deg=bias_slope_mm_per_deg, sigma_mm=sigma_mm,
        dust_percent=dust_percent, sets=list(sets), random_bays=random_bays,
        work=None if work is None else os.fspath(work),
    )
    return json.loads(_native.evaluate_calibration_accuracy(args))
