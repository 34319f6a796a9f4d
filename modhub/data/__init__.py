"""Offline datasets: the in-memory dataset, digests, normalisation stats, sketches, importers and D4RL-
style generation.

Public API (import from here): :class:`OfflineDataset` and :func:`concat`; :class:`NormStats`;
:class:`DatasetSketch`; :class:`BatchSampler`; the importers :func:`load_d4rl_hdf5`,
:func:`load_minari`, :func:`load_npz`, :func:`load_dataset_file` and :func:`detect_format`.
"""

from modhub.data.dataset import OfflineDataset, concat
from modhub.data.importers import detect_format, load_d4rl_hdf5, load_dataset_file, load_minari, load_npz
from modhub.data.normstats import NormStats
from modhub.data.sampler import BatchSampler
from modhub.data.sketch import DatasetSketch

__all__ = [
    "BatchSampler",
    "DatasetSketch",
    "NormStats",
    "OfflineDataset",
    "concat",
    "detect_format",
    "load_d4rl_hdf5",
    "load_dataset_file",
    "load_minari",
    "load_npz",
]
