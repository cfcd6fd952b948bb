"""Type hints of bedscan's native module (src/lib.rs). Use the public API in bedscan/__init__.py:
these take and return raw JSON text and column bytes."""

import os
from typing import Optional, Union

_Path = Union[str, os.PathLike[str]]

class BedscanError(Exception):
    """Any error of bedscan; its message is the one the `bedscan` command prints."""

class PipelineError(BedscanError):
    """The pipeline file or a param is invalid (file:line:column, stage and option named)."""

class RunError(BedscanError):
    """A run failed: a stage returned an error, or an output could not be written."""

class SceneError(BedscanError):
    """A simulator scene is invalid, or its recording could not be written."""

class LasError(BedscanError):
    """A LAS/LAZ file cannot be read or written."""

class EvaluateError(BedscanError):
    """An evaluation cannot be set up."""

def run(pipeline: _Path, sets: list[str], out: Optional[_Path] = None,
        threads: Optional[int] = None) -> str:
    """report.json's content as JSON text."""

def validate(pipeline: _Path, sets: list[str]) -> list[str]:
    """The plan's warnings."""

def read_las(path: _Path) -> tuple[str, list[tuple[str, str, bytearray]]]:
    """(frame letter, [(column, numpy dtype name, native-order bytes)])."""

def write_las(path: _Path, frame: str, n: int, columns: dict[str, bytes]) -> None:
    """Columns as native-order bytes of their dtypes, n points each."""

def simulate(scene: _Path, out: _Path, seed: Optional[int] = None) -> str:
    """truth.json's content as JSON text."""

def evaluate(request: str, work: Optional[str] = None) -> str:
    """`bedscan evaluate --json`'s output; ``request`` is the options as JSON (bedscan_eval's
    EvalRequest: bedscan.evaluate's keywords but ``work``)."""

def evaluate_calibration_accuracy(args: dict) -> str:
    """`bedscan evaluate --calibration-accuracy --json`'s output."""

def _plugin_worker() -> None:
    """The worker process of an isolated plugin (never returns)."""
