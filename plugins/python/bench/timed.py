"""Segmenters for call_overhead.py: they time themselves, so that the plugin stage's wall
time minus the function's own time is what bedscan adds around the call."""

import time

import numpy as np


def _record(options, started):
    with open(options["timing_file"], "a") as f:
        f.write("%.9f\n" % (time.perf_counter() - started))


def segment(cloud, options):
    """The least a segmenter does: one label per point (everything "other", 1)."""
    started = time.perf_counter()
    labels = np.ones(len(cloud["x"]), dtype=np.uint8)
    _record(options, started)
    return labels


def segment_copying(cloud, options):
    """The same, after copying every column: what passing the cloud by copy would cost."""
    started = time.perf_counter()
    copies = {name: np.array(column, copy=True) for name, column in cloud.items()}
    labels = np.ones(len(copies["x"]), dtype=np.uint8)
    _record(options, started)
    return labels
