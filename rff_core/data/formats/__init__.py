"""Interchange formats: NPZ, D4RL-style HDF5 and Minari (the native format is :mod:`rff_core.data.native`)."""

from rff_core.data.formats.d4rl_hdf5 import from_d4rl_hdf5, to_d4rl_hdf5
from rff_core.data.formats.flat import episode_ends, from_flat_arrays
from rff_core.data.formats.minari_format import from_minari, to_minari
from rff_core.data.formats.npz import from_npz, to_npz

__all__ = [
    "episode_ends",
    "from_d4rl_hdf5",
    "from_flat_arrays",
    "from_minari",
    "from_npz",
    "to_d4rl_hdf5",
    "to_minari",
    "to_npz",
]
