"""The study's experiment: the collection box past the chute's end, its partitions, and the
segregation intensity of where the beads come to rest (paper Eq. 1). Host-side numpy, except
the walls (walls.LabRectangle, which the step evaluates).

The box stands level in the lab (docs/physics.md, "The experiment"). Lab coordinates (m):
X across (the chute frame's x), H horizontal and downstream, V vertical and up, about the exit's
lowest point (0, -Rc, L) of the chute frame; walls.lab_axes turns them into the chute frame at
an angle. The box's floor is the rectangle V = -drop, |X| <= width/2, start <= H <= start +
length; four side walls of `wall_height` stand on it, its top is open; dividers of
`divider_height` cut the floor into `n_partitions` equal partitions along H ("along") or X
("across").
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from jaxchute import chute
from jaxchute.domain import Domain
from jaxchute.state import FLOWING
from jaxchute.walls import LabBox, LabRectangle, lab_axes, up_of

__all__ = ["pivot", "walls", "domain", "lab_coordinates", "partition_of", "segregation_intensity_expt", "summary"]


class Box(NamedTuple):
    """The box as a chute's domain takes it (chute.domain): its walls, and the speed (m/s) below
    which its beads rest."""

    walls: tuple
    rest_speed: float


def domain(config, dtype, n: int, column_depth: float) -> Domain:
    """The chute's domain (chute.domain) with the box below its exit: a bead's exit is its first
    crossing of z = L, it flies on into the box, and a run ends once every bead rests in it
    (domain.at_rest)."""
    box = Box((LabBox(walls(config)),), config.collection.rest_speed)
    return chute.domain(config, dtype, n, column_depth, box)


def pivot(config) -> tuple:
    """The chute-frame point (m) about which the lab frame turns: the exit's lowest point."""
    return (0.0, -config.chute.radius, config.chute.length)


def walls(config) -> tuple:
    """The box's walls (LabRectangle): floor, upstream and downstream walls, the two sides, then
    the dividers (none where divider_height is 0 or there is one partition). The model runs them
    as one walls.LabBox; the LIGGGHTS deck writes one STL each."""
    box, p = config.collection, pivot(config)
    h_mid, h_half = box.start + box.length / 2, box.length / 2
    x_half, v_floor = box.width / 2, -box.drop
    v_mid, v_half = v_floor + box.wall_height / 2, box.wall_height / 2
    out = [
        LabRectangle(p, (0.0, h_mid, v_floor), 2, (x_half, h_half), "box_floor"),
        LabRectangle(p, (0.0, box.start, v_mid), 1, (x_half, v_half), "box_upstream"),
        LabRectangle(p, (0.0, box.start + box.length, v_mid), 1, (x_half, v_half), "box_downstream"),
        LabRectangle(p, (-x_half, h_mid, v_mid), 0, (h_half, v_half), "box_side_minus"),
        LabRectangle(p, (x_half, h_mid, v_mid), 0, (h_half, v_half), "box_side_plus"),
    ]
    if box.divider_height > 0:
        d_mid, d_half = v_floor + box.divider_height / 2, box.divider_height / 2
        for k in range(1, box.n_partitions):
            if box.direction == "along":
                centre, axis, half = (0.0, box.start + k * box.length / box.n_partitions, d_mid), 1, (x_half, d_half)
            else:
                centre, axis, half = (-x_half + k * box.width / box.n_partitions, h_mid, d_mid), 0, (h_half, d_half)
            out.append(LabRectangle(p, centre, axis, half, f"box_divider_{k}"))
    return tuple(out)


def lab_coordinates(position, config, angle_deg) -> np.ndarray:
    """(..., 3) lab coordinates (X, H, V) (m) of chute-frame positions (..., 3) at angle_deg."""
    axes = np.asarray(lab_axes(up_of(angle_deg)))
    return (np.asarray(position, np.float64) - np.array(pivot(config))) @ axes.T


def partition_of(position, config, angle_deg) -> np.ndarray:
    """(N,) int: the partition (0 .. n_partitions-1, upstream or x < 0 first) each chute-frame
    position lies over, inside the box (on its floor's footprint, below its walls' top); -1 for
    a position outside it."""
    box = config.collection
    x, h, v = np.moveaxis(lab_coordinates(position, config, angle_deg), -1, 0)
    inside = (np.abs(x) <= box.width / 2) & (h >= box.start) & (h <= box.start + box.length)
    inside &= (v >= -box.drop) & (v <= -box.drop + box.wall_height)
    along = (h - box.start) / box.length if box.direction == "along" else (x + box.width / 2) / box.width
    index = np.minimum(np.floor(along * box.n_partitions), box.n_partitions - 1).astype(np.int64)
    return np.where(inside, index, -1)


def segregation_intensity_expt(partition, species, volume, n_partitions: int, n_species: int):
    """Paper Eq. 1 per species k (docs/physics.md):

        S_k = sqrt( mean_p (phi_kp - phi_k0)^2 ),   over the partitions p holding a bead,

    phi_kp the volume fraction of species k among the beads resting in partition p, phi_k0 its
    fraction among all the beads (`partition` -1: not in the box, counted in phi_k0 only).
    `volume` (N,) of each bead (any unit). Returns S (n_species,), the bead counts (P, S) and the
    volume fractions phi (P, S) (NaN in empty partitions), and phi_0 (S,)."""
    partition, species = np.asarray(partition, np.int64), np.asarray(species, np.int64)
    volume = np.asarray(volume, np.float64)
    counts = np.zeros((n_partitions, n_species), np.int64)
    volumes = np.zeros((n_partitions, n_species))
    inside = partition >= 0
    np.add.at(counts, (partition[inside], species[inside]), 1)
    np.add.at(volumes, (partition[inside], species[inside]), volume[inside])
    phi0 = np.bincount(species, weights=volume, minlength=n_species) / volume.sum()
    total = volumes.sum(axis=1, keepdims=True)
    full = total[:, 0] > 0
    phi = np.where(total > 0, volumes / np.where(total > 0, total, 1.0), np.nan)
    s = np.sqrt(np.mean((phi[full] - phi0) ** 2, axis=0)) if full.any() else np.full(n_species, np.nan)
    return s, counts, phi, phi0


def summary(config, position, species, diameter, status, velocity) -> dict:
    """The `collection` group of a run (results.py): per bead its final position (N, 3) m in the
    chute frame and lab frame, species, partition (-1: not in the box) and whether it rests
    (slower than rest_speed); per partition and species the counts and volume fractions; phi_0
    and S_expt per species (Eq. 1), and how many beads rest in the box."""
    box = config.collection
    n_species = len(config.species)
    partition = partition_of(position, config, config.chute.angle_deg)
    partition = np.where(np.asarray(status) == FLOWING, partition, -1)
    volume = math.pi / 6 * np.asarray(diameter, np.float64) ** 3
    s, counts, phi, phi0 = segregation_intensity_expt(partition, species, volume, box.n_partitions, n_species)
    speed = np.linalg.norm(np.asarray(velocity, np.float64), axis=-1)
    return {
        "position": np.asarray(position, np.float64),
        "position_lab": lab_coordinates(position, config, config.chute.angle_deg),
        "species": np.asarray(species, np.int32),
        "partition": partition.astype(np.int64),
        "resting": (partition >= 0) & (speed < box.rest_speed),
        "counts": counts,
        "phi": phi,
        "phi_0": phi0,
        "segregation_intensity": s,
        "n_collected": int(np.sum(partition >= 0)),
        "n_partitions": int(box.n_partitions),
        "direction": box.direction,
    }
