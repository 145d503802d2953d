"""Map perturbations for the tests of whether a predictor reads the map: a rigid lateral
shift of every element (by a lane width) and another scene's map."""

from __future__ import annotations

import dataclasses

import numpy as np

from simbench.data.map_estimate import MapEstimate
from simbench.models.predictor.data import PredictorDataset


def shifted(est: MapEstimate, dy: float) -> MapEstimate:
    """`est` moved by `dy` metres along the ego's y axis (left); uncertainty unchanged."""
    return dataclasses.replace(est, mean=est.mean + np.asarray([0.0, dy], np.float32))


def perturb_maps(ds: PredictorDataset, shift: float = 0.0, wrong: bool = False) -> None:
    """Perturb the maps of `ds` in place.

    shift: metres, every element moved left by this much. wrong: each keyframe gets the map of
    a keyframe of another scene — the one half the dataset away in order (keyframes are in
    scene order, so with more than one scene it is another scene's), deterministic.
    """
    if wrong:
        scene = [s.frame_id.split("-")[0] for s, _ in ds.items]
        maps = [m for _, m in ds.items]
        half = len(maps) // 2
        picks = []
        for i in range(len(maps)):
            j = (i + half) % len(maps)
            while scene[j] == scene[i] and j != i:  # one scene only: any other keyframe
                j = (j + 1) % len(maps)
            picks.append(maps[j])
        ds.items = [(s, m) for (s, _), m in zip(ds.items, picks)]
    if shift:
        ds.items = [(s, shifted(m, shift)) for s, m in ds.items]
