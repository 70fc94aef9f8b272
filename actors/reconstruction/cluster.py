"""Landmarks of one fruit merged into one: DBSCAN with a neighbourhood tied to the fruit radius.

Id switches in the tracker, a fruit seen by two cameras, or a track broken by occlusion all leave
several landmarks of one fruit, a few centimetres apart; two different fruit are at least two radii
apart (centre to centre). So eps sits between: `eps_radii` fruit radii.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sklearn.cluster import DBSCAN


@dataclass
class Clusters:
    labels: np.ndarray  # (L,) cluster of each landmark (-1: in no counted fruit)
    centres: np.ndarray  # (K, 3) weighted mean of each cluster's landmarks
    sizes: np.ndarray  # (K,) landmarks per cluster
    weights: np.ndarray  # (K,) total observations per cluster

    def __len__(self) -> int:
        return len(self.centres)

    def subset(self, keep: np.ndarray) -> Clusters:
        """The clusters where `keep` is True, renumbered; landmarks of the others get label -1."""
        keep = np.asarray(keep, bool)
        new = np.full(len(keep) + 1, -1, np.int64)  # the extra slot maps label -1 to -1
        new[np.flatnonzero(keep)] = np.arange(int(keep.sum()))
        return Clusters(new[self.labels], self.centres[keep], self.sizes[keep], self.weights[keep])


def cluster_landmarks(
    xyz: np.ndarray, weights: np.ndarray | None = None, fruit_radius_m: float = 0.04, eps_radii: float = 1.5
) -> Clusters:
    """One cluster per fruit; every landmark belongs to one (min_samples 1: a lone landmark is a fruit)."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    w = np.ones(len(xyz)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if fruit_radius_m <= 0 or eps_radii <= 0:
        raise ValueError(
            f"cluster: fruit_radius_m and eps_radii must be > 0, got {fruit_radius_m}, {eps_radii}"
        )
    if len(xyz) == 0:
        return Clusters(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0))
    labels = DBSCAN(eps=eps_radii * fruit_radius_m, min_samples=1).fit_predict(xyz).astype(np.int64)
    k = int(labels.max()) + 1
    sums = np.zeros((k, 3))
    np.add.at(sums, labels, xyz * w[:, None])
    wsum = np.bincount(labels, weights=w, minlength=k)
    sizes = np.bincount(labels, minlength=k)
    return Clusters(labels, sums / wsum[:, None], sizes, wsum)
