"""The lists' room: how much the neighbour, contact and facet lists of a case hold
(`Capacities`, an immutable value that runs grow and return), and the room a case's runs
learned, kept beside the compilation cache.

    capacities = Capacities.initial(model)             # the first guess
    capacities = capacities.grown_contacts(n_held)     # after an overflow: a new value
    capacities = capacities.grown_walls(n_held)        # the same, of the walls' contact lists
    capacities = recall(folder, config, angles)        # None: no run of this case kept one
    remember(folder, config, angles, capacities)       # after a run: its fitted room

A run learns the room of its lists by overflowing them: each growth reruns a chunk and compiles
a program for the new shape. A later run of the same case that starts from the room the earlier
one ended with (its contact lists fitted to the most contacts its steps needed,
`Capacities.fitted`) reruns nothing and compiles, or loads from the cache, only the programs of
those shapes. The room is kept per case: the config (fully resolved, its seed and angle left
out: seeds share their statistics) and the angles run together (a 15 degree bed needs more room
than a 60 degree stream), as one small JSON file in ``<cache folder>/capacities/``. A file that
cannot be read is ignored (a run learns its room again); a run that needs more than it recalled
grows it as before.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np

from jaxchute import in_play, mesh, neighbors
from jaxchute._jaxmd import partition
from jaxchute.config import config_to_toml, replace

__all__ = ["Capacities", "recall", "remember", "case_key"]

SUBFOLDER = "capacities"

GROWTH = 1.5  # neighbour-list capacity factor after an overflow (its need is known: max_occupancy)
CONTACT_GROWTH = 2.0  # contact-list capacity factor after an overflow (its need past the room is not known)
CONTACT_MARGIN = 1.25  # room kept for a later run (room.py) above the most contacts a run's steps needed,
# where its room was more than CONTACT_SLACK times that (else its room: its programs are compiled).
# The contact law runs on every row of the room (~0.24 us a row a step on this project's CPU): at
# 15 degrees a room of 1001 for a need of 541 (grown 2x from the first guess) made a step 15 % slower
# than the refitted 677, far more over a run than the one compilation the refit costs.
CONTACT_SLACK = 1.5
CONTACTS_PER_PARTICLE = 0.25  # initial room of the contact lists (touching pairs, particles on a listed wall)
# ... and at least one contact per particle up to this many: a few particles in play are a dense
# packet or clump (the README's 100-particle cases need ~0.9 per particle), and cost little a step
CONTACTS_AT_LEAST = 128
# initial room of the neighbour lists (pairs within their radii plus the skin): the paper case
# holds at most 1.2-1.8 per particle at 30-60 degrees, 3.1 in the dense bed at 15
PAIRS_PER_PARTICLE = 2.5
# first room of a mesh's candidate pairs: the study's flow at 30 degrees holds ~0.6 per particle
# (those within their radius plus the skin of a facet, ~8 facets each)
FACET_PAIRS_PER_PARTICLE = 1.0
FACET_PAIRS_AT_LEAST = 512
# first room of the particles in a mesh's wide facet cells at a search (mesh.FacetCells: the
# cells around a node where many facets meet, as the end wall's fan centre)
FACET_SPILL = 8

# a periodic bed's first room, per sphere (the base included): configs/periodic.toml's bed needs
# 5.4 pairs (each pair's radii plus the skin) and 1.0 touching pairs per sphere from its first
# steps (5.5 and 1.0 tiled 2 x 2 after 1 s of flow), so ~1.2 x that: each growth is a compilation,
# and a step pays for every row of the room (the old 10 and 2 made a step of the 9144-sphere bed
# ~30 % slower than its fitted room: docs/measurements.md)
BED_PAIRS = 6.5
BED_CONTACTS = 1.25
# ... and of its floor's contact list: the few spheres that slip between the base's touch it
BED_WALL_CONTACTS = 0.02
CONTACTS_ALL_PAIRS = 4  # touching pairs per particle a heap of beads has room for (~3 in a random pile)


@dataclass(frozen=True)
class Capacities:
    """Room of the lists, per number of particles a step holds (a subset size): learned by
    overflow, grown by `grown_*` (new values), kept by the caller for its next runs.

    pairs: ((size, room for pairs), ...) once grown (else PAIRS_PER_PARTICLE per particle);
    contacts: ((size, room for touching pairs), ...) once grown (else CONTACTS_PER_PARTICLE per
    particle, and one per particle up to CONTACTS_AT_LEAST); walls: the same of the walls'
    contact lists (particles touching one listed wall, a mesh's touching candidate pairs), with
    the same first guess; row: particles per row of three cells; n: particles of the case;
    peaks, wall_peaks: ((size, most contacts a step of that size needed), ...) and pair_peaks:
    ((size, most pairs its lists held), ...), seen by the runs so far (`seen_contacts`,
    `seen_walls`, `seen_pairs`), from which `fitted` sizes the lists of later runs. facets:
    candidate facets per particle (K) of a mesh wall (0: none), grown as the lists are;
    facet_pairs: ((size, room for candidate pairs of flowing particles), ...) once grown (else
    FACET_PAIRS_PER_PARTICLE per particle);
    facet_spill: particles in the wide cells of a mesh's facet table at a search (FACET_SPILL
    at first), grown as the lists are.
    """

    n: int
    row: int
    pairs: tuple = ()
    contacts: tuple = ()
    peaks: tuple = ()
    pair_peaks: tuple = ()
    walls: tuple = ()
    wall_peaks: tuple = ()
    facets: int = 0
    facet_pairs: tuple = ()
    facet_spill: int = 0

    @classmethod
    def initial(cls, model) -> Capacities:
        """The first guess for a model.Model; for a list of all pairs (domain.Domain.all_pairs:
        the experiment's few beads) room for every pair and CONTACTS_ALL_PAIRS contacts per
        particle, so that its runs do not grow (each growth is a compilation of its program);
        for a periodic bed, a dense bed's."""
        domain = model.domain
        if domain.mesh is not None:
            return cls(n=model.n, row=domain.row_capacity, facets=mesh.first_room(domain.mesh), facet_spill=FACET_SPILL)
        if domain.n_frozen:  # a periodic bed is dense from its first steps: room for it, not for a stream
            n = model.n
            return cls(
                n=n,
                row=domain.row_capacity,
                pairs=((n, math.ceil(BED_PAIRS * n)),),
                contacts=((n, math.ceil(BED_CONTACTS * n)),),
                walls=((n, max(math.ceil(BED_WALL_CONTACTS * n), min(n, CONTACTS_AT_LEAST))),),
            )
        if not domain.all_pairs:
            return cls(n=model.n, row=domain.row_capacity)
        held = in_play.sizes(model.n)
        return cls(
            n=model.n,
            row=domain.row_capacity,
            pairs=tuple((m, max(m * (m - 1) // 2, 1)) for m in held),
            contacts=tuple((m, CONTACTS_ALL_PAIRS * m) for m in held),
            walls=tuple((m, CONTACTS_ALL_PAIRS * m) for m in held),
        )

    def list_sizes(self, n_held: int) -> tuple[int, int]:
        """(room for pairs, particles per row of cells) of the lists of a step holding `n_held`
        particles. The list of every particle has room for the pairs of any size, since a chunk
        puts its subset's pairs back into it (`in_play.scatter`): for every size grown, and a size
        not seen starts from its first guess, at most the whole list's own room (which a fit,
        `fitted`, may have made less: a 60-bead case's 16 pairs against a 32-bead subset's 80);
        a subset that needs more overflows and grows as any list does."""
        rooms = dict(self.pairs)
        whole = rooms.get(self.n, math.ceil(PAIRS_PER_PARTICLE * self.n))
        if n_held == self.n:
            room = max([whole, *rooms.values()])
        else:
            room = rooms.get(n_held, min(math.ceil(PAIRS_PER_PARTICLE * n_held), whole))
        row = neighbors.COMPACT_ROW  # whole rows for `neighbors.compact`: no padding per step
        return row * math.ceil(room / row), self.row

    def contact_room(self, n_held: int) -> int:
        """Room of the pairs' contact list of a step holding `n_held` particles (each size on its
        own: a subset near the insertion face is denser than the whole flow)."""
        return dict(self.contacts).get(n_held, _first_contact_room(n_held))

    def wall_room(self, n_held: int) -> int:
        """Room of the walls' contact lists of a step holding `n_held` particles: the most
        particles touching one listed wall, or a mesh's touching candidate pairs."""
        return dict(self.walls).get(n_held, _first_contact_room(n_held))

    def grown_lists(self, overflowed_nbrs, factor=GROWTH) -> Capacities:
        """More room where `overflowed_nbrs` ran out (pairs, for lists of its size, or places in
        a row of cells; a batch of lists counts as one)."""
        n_held = overflowed_nbrs.reference_position.shape[-2]
        code = int(np.bitwise_or.reduce(np.ravel(jax.device_get(overflowed_nbrs.error.code))))
        pairs, row = dict(self.pairs), self.row
        if code & partition.PEC.NEIGHBOR_LIST_OVERFLOW:
            pairs[n_held] = int(overflowed_nbrs.max_occupancy * factor) + 1
        if code & partition.PEC.CELL_LIST_OVERFLOW:
            row = int(overflowed_nbrs.cell_list_capacity * factor) + 1
        return dataclasses.replace(self, pairs=tuple(sorted(pairs.items())), row=row)

    def holding(self, pairs: int, facets: int) -> Capacities:
        """Room for a start of `pairs` open contacts in the list of every particle and `facets`
        candidate facets per particle (model.resumed_state), or these capacities if they hold it."""
        rooms = dict(self.pairs)
        if pairs > self.list_sizes(self.n)[0]:
            rooms[self.n] = pairs
        return dataclasses.replace(self, pairs=tuple(sorted(rooms.items())), facets=max(self.facets, facets))

    def grown_contacts(self, n_held: int, factor=CONTACT_GROWTH) -> Capacities:
        """More room in the pairs' contact list of steps holding `n_held` particles."""
        contacts = dict(self.contacts)
        contacts[n_held] = int(self.contact_room(n_held) * factor) + 1
        return dataclasses.replace(self, contacts=tuple(sorted(contacts.items())))

    def grown_walls(self, n_held: int, factor=CONTACT_GROWTH) -> Capacities:
        """More room in the walls' contact lists of steps holding `n_held` particles."""
        walls = dict(self.walls)
        walls[n_held] = int(self.wall_room(n_held) * factor) + 1
        return dataclasses.replace(self, walls=tuple(sorted(walls.items())))

    def facet_pair_room(self, n_held: int) -> int:
        """Room of a mesh's candidate pairs (particle, facet) in a step holding `n_held` particles."""
        if not self.facets:
            return 0
        first_guess = max(math.ceil(FACET_PAIRS_PER_PARTICLE * n_held), min(n_held * self.facets, FACET_PAIRS_AT_LEAST))
        return dict(self.facet_pairs).get(n_held, first_guess)

    def grown_facet_pairs(self, n_held: int, peak: int, factor=GROWTH) -> Capacities:
        """Room for `peak` candidate pairs and more (`factor`), in steps holding `n_held` particles."""
        rooms = dict(self.facet_pairs)
        rooms[n_held] = max(int(peak * factor) + 1, self.facet_pair_room(n_held) + 1)
        return dataclasses.replace(self, facet_pairs=tuple(sorted(rooms.items())))

    def grown_facet_spill(self, peak: int, factor=GROWTH) -> Capacities:
        """Room for `peak` particles in the wide facet cells at a search and more (`factor`)."""
        return dataclasses.replace(self, facet_spill=max(int(peak * factor) + 1, self.facet_spill + 1))

    def grown_facets(self, peak: int, factor=GROWTH) -> Capacities:
        """Room for more candidate facets per particle, where a particle had `peak` within reach."""
        return dataclasses.replace(self, facets=max(int(peak * factor) + 1, self.facets + 1))

    def seen_contacts(self, n_held: int, peak: int) -> Capacities:
        """These capacities, having seen steps holding `n_held` particles need room for `peak` contacts."""
        return dataclasses.replace(self, peaks=_raised(self.peaks, n_held, peak))

    def seen_walls(self, n_held: int, peak: int) -> Capacities:
        """These capacities, having seen steps holding `n_held` particles need room for `peak` wall contacts."""
        return dataclasses.replace(self, wall_peaks=_raised(self.wall_peaks, n_held, peak))

    def seen_pairs(self, n_held: int, peak: int) -> Capacities:
        """These capacities, having seen the lists of steps holding `n_held` particles hold `peak` pairs."""
        if peak <= 0:  # no rebuild: nothing seen
            return self
        return dataclasses.replace(self, pair_peaks=_raised(self.pair_peaks, n_held, peak))

    def fitted(self, margin=CONTACT_MARGIN, slack=CONTACT_SLACK) -> Capacities:
        """The capacities for a later run of the case: the room of each size's contact lists
        and neighbour lists as it is where it held the most the size needed with less than
        `slack` times that to spare (its programs are compiled: a later run loads them), else
        `margin` above that need; the sizes not seen as they are."""

        def fit(rooms, peaks, room_of, least=lambda size: 1):
            rooms = dict(rooms)
            for size, peak in peaks:
                room = room_of(size)
                rooms[size] = room if peak <= room <= slack * peak else max(least(size), math.ceil(margin * peak))
            return tuple(sorted(rooms.items()))

        return dataclasses.replace(
            self,
            contacts=fit(self.contacts, self.peaks, self.contact_room),
            # a wall none touched in a run (a bed's floor) is touched in the next: room for a few
            walls=fit(self.walls, self.wall_peaks, self.wall_room, lambda size: min(size, CONTACTS_AT_LEAST)),
            pairs=fit(self.pairs, self.pair_peaks, lambda size: self.list_sizes(size)[0]),
        )


def _first_contact_room(n_held: int) -> int:
    """The first guess of a contact list's room in a step holding `n_held` particles."""
    return max(math.ceil(CONTACTS_PER_PARTICLE * n_held), min(n_held, CONTACTS_AT_LEAST))


def _raised(peaks: tuple, n_held: int, peak: int) -> tuple:
    """`peaks` ((size, peak), ...) with the peak of size `n_held` raised to at least `peak`."""
    peaks = dict(peaks)
    peaks[n_held] = max(int(peak), peaks.get(n_held, 0))
    return tuple(sorted(peaks.items()))


def case_key(config, angles) -> str:
    """A name for the case of `config` run at `angles` (deg), whatever its seed."""
    plain = replace(config, chute={"angle_deg": 0.0}, insertion={"seed": 0})
    angles = ",".join(f"{float(a):.12g}" for a in sorted(set(angles)))
    return hashlib.sha256(f"{config_to_toml(plain)}\nangles = {angles}\n".encode()).hexdigest()[:24]


def _path(folder, config, angles) -> Path:
    return Path(folder) / SUBFOLDER / f"{case_key(config, angles)}.json"


def recall(folder, config, angles) -> Capacities | None:
    """The room kept for the case (None: none kept, no `folder`, or a file that cannot be read)."""
    if not folder:
        return None
    try:
        d = json.loads(_path(folder, config, angles).read_text())
        return Capacities(
            n=int(d["n"]),
            row=int(d["row"]),
            pairs=tuple((int(m), int(r)) for m, r in d["pairs"]),
            contacts=tuple((int(m), int(r)) for m, r in d["contacts"]),
            walls=tuple((int(m), int(r)) for m, r in d.get("walls", [])),
            facets=int(d.get("facets", 0)),
            facet_pairs=tuple((int(m), int(r)) for m, r in d.get("facet_pairs", [])),
            facet_spill=int(d.get("facet_spill", 0)),
        )
    except (OSError, ValueError, KeyError, TypeError):
        return None


def remember(folder, config, angles, capacities: Capacities) -> None:
    """Keep the fitted room of `capacities` for the case's next runs (nothing without `folder`)."""
    if not folder:
        return
    fitted = capacities.fitted()
    path = _path(folder, config, angles)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(
        {
            "n": fitted.n,
            "row": fitted.row,
            "pairs": fitted.pairs,
            "contacts": fitted.contacts,
            "walls": fitted.walls,
            "facets": fitted.facets,
            "facet_pairs": fitted.facet_pairs,
            "facet_spill": fitted.facet_spill,
        }
    )
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")  # written whole, then renamed
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)
