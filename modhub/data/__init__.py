"""Offline datasets and what modhub derives from them.

The in-memory dataset, digests, normalisation stats, sketches, importers and D4RL-style generation.

Public API (import from here): :class:`OfflineDataset` and :func:`concat`; :class:`NormStats`;
:class:`DatasetSketch`; :class:`BatchSampler`; the importers :func:`load_d4rl_hdf5`,
:func:`load_minari`, :func:`load_npz`, :func:`load_dataset_file` and :func:`detect_format`.
The names are imported on first use (:func:`modhub.config.lazy_exports`): ``normstats`` needs
torch and ``importers`` h5py, which a light submodule (``scores``, ``canonical``) must not pull in.
"""

from typing import TYPE_CHECKING

from modhub.config import lazy_exports

if TYPE_CHECKING:
    from modhub.data.dataset import OfflineDataset, concat
    from modhub.data.importers import detect_format, load_d4rl_hdf5, load_dataset_file, load_minari, load_npz
    from modhub.data.normstats import NormStats
    from modhub.data.sampler import BatchSampler
    from modhub.data.sketch import DatasetSketch

_EXPORTS = {
    "OfflineDataset": "dataset", "concat": "dataset",
    "detect_format": "importers", "load_d4rl_hdf5": "importers", "load_dataset_file": "importers",
    "load_minari": "importers", "load_npz": "importers",
    "NormStats": "normstats",
    "BatchSampler": "sampler",
    "DatasetSketch": "sketch",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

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
