"""Explicit randomness: every random draw derives from (dataset seed, object uid, purpose).

So any object regenerates alone, identically, whatever the worker or order it runs in.
"""

from __future__ import annotations

import zlib

import numpy as np


def stable_hash32(text: str) -> int:
    """A process-independent 32-bit hash (Python's ``hash`` is salted per process)."""
    return zlib.crc32(text.encode("utf-8")) & 0xFFFFFFFF


def rng_for(dataset_seed: int, uid: str, purpose: str) -> np.random.Generator:
    """A fresh generator for one purpose ("shape", "cameras", "lights", "lidar", ...) of one object."""
    seq = np.random.SeedSequence(entropy=int(dataset_seed), spawn_key=(stable_hash32(uid), stable_hash32(purpose)))
    return np.random.default_rng(seq)
