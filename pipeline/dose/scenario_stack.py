"""Several error scenarios' dose of the same spots, seen as one stack with their rows laid end to
end (docs/method.md §7.5.3).

An IPAO controller that plans on the expectation over setup / range error scenarios needs, for a
spot in a phase, every scenario's dose of it at once: rows ``k * n_vox .. (k + 1) * n_vox - 1``
are scenario k's. Copying the scenarios into one taller CSC (what ipao did first) held the
nominal dose twice, and the copy's index arithmetic another two stacks' worth of int64: on P114
(618 million nonzeros per scenario, 4.9 GB) nominal plus two range errors needed about 40 GB at
its peak and 25 GB after, more than the machine's 24. :class:`ScenarioStack` keeps the members
as they are, shares them with whoever else holds them (the run's nominal stack, the perturbed
dose the patient receives), and gives the products the controller takes of the taller matrix
(the dose, a layer's matrix, the phase-averaged belief) member by member, in the same order of
summation, so every number is the one the copy gave, bit for bit.
"""

from __future__ import annotations

import numpy as np

from .products import PhaseStack, expected_stack, layer_matrix


class ScenarioStack:
    """The error scenarios' stacks of the same spots and phases, rows end to end.

    Parameters
    ----------
    members : list of PhaseStack
        Scenario k's dose-influence matrices, Gy/MU, all (n_vox, n_spots) in n_phases phases.
        They are kept, not copied.

    Attributes
    ----------
    n_vox : int
        ``len(members) * members[0].n_vox``: the rows of all scenarios.
    n_spots, n_phases : int
        The members'.
    """

    def __init__(self, members: list[PhaseStack]):
        if not members:
            raise ValueError("no scenario stacks")
        first = members[0]
        for st in members:
            if not isinstance(st, PhaseStack):
                raise TypeError("a ScenarioStack's members are PhaseStacks")
            if (st.n_vox, st.n_spots, st.n_phases) != (first.n_vox, first.n_spots, first.n_phases):
                raise ValueError("scenario stacks of different shapes")
        self.members = list(members)
        self.member_vox = first.n_vox
        self.n_vox = len(members) * first.n_vox
        self.n_spots, self.n_phases = first.n_spots, first.n_phases
        self._expected: dict[bytes, ScenarioStack] = {}

    @property
    def nnz(self) -> int:
        return sum(st.nnz for st in self.members)

    def _rows(self, k: int) -> slice:
        return slice(k * self.member_vox, (k + 1) * self.member_vox)

    def dose(self, phases: np.ndarray, weights: np.ndarray, spots: np.ndarray | None = None,
             out: np.ndarray | None = None) -> np.ndarray:
        """``out += sum_i p_{spots_i}^{phases_i} weights_i`` on every scenario's rows; returns the
        (n_vox,) float64 dose, Gy (see :meth:`ipao.dose.products.PhaseStack.dose`)."""
        if out is None:
            out = np.zeros(self.n_vox)
        for k, st in enumerate(self.members):
            st.dose(phases, weights, spots=spots, out=out[self._rows(k)])
        return out

    def layer_matrix(self, spots: np.ndarray, phases: np.ndarray):
        """The (spot, phase) columns on the rows they touch, ``rows, rptr, ridx, rdata``, as
        :func:`ipao.dose.products.layer_matrix` gives them for one stack: the members' blocks
        one after the other (rows sorted, each row's columns ascending)."""
        parts = [layer_matrix(st, spots, phases) for st in self.members]
        rows = np.concatenate([p[0] + k * self.member_vox for k, p in enumerate(parts)])
        starts = np.cumsum([0] + [int(p[1][-1]) for p in parts])
        rptr = np.concatenate([parts[0][1][:1]]
                              + [p[1][1:] + starts[k] for k, p in enumerate(parts)])
        ridx = np.concatenate([p[2] for p in parts])
        rdata = np.concatenate([p[3] for p in parts])
        return rows, rptr, ridx, rdata

    def expected(self, occupancy: np.ndarray) -> ScenarioStack:
        """Every member's phase-averaged one-phase stack (:func:`ipao.dose.products.
        expected_stack`), rows end to end; kept, one occupancy at a time."""
        key = np.asarray(occupancy, dtype=np.float64).tobytes()
        if key not in self._expected:
            self._expected.clear()
            self._expected[key] = ScenarioStack([expected_stack(st, occupancy)
                                                 for st in self.members])
        return self._expected[key]
