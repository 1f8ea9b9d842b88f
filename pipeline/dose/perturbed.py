"""Perturbed dose of an existing spot file: its spots and voxel rows under setup and range
errors (issue 36; docs/method.md §4.4; the scenarios: :mod:`ipao.dose.uncertainty`).

The phantom and plan geometry are rebuilt from the file's configuration
(:func:`ipao.dose.generate.rebuild_for`), every phase's matrix is computed again by the file's
own dose engine under the error, and each scenario goes to its own sidecar file
(:func:`ipao.core.store.write_uncertainty_dose`). A scenario already stored for this version
of the spot file is kept (a killed run resumes), unless ``force``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..model.motion import N_PHASES
from .generate import phase_matrix, rebuild_for
from .uncertainty import ErrorScenario


@dataclass
class PerturbedReport:
    """What one scenario's computation produced."""

    scenario: str
    path: Path
    seconds: float
    nnz: int
    file_bytes: int
    kept: bool  # already stored: nothing computed

    def line(self) -> str:
        if self.kept:
            return f"  {self.scenario:<22} kept   {self.path} (already stored)"
        return (f"  {self.scenario:<22} {self.seconds:7.1f} s  nnz {self.nnz:>12,d}  "
                f"{self.file_bytes / 1e6:8.1f} MB  {self.path}")


def generate_perturbed(spot_file: str | Path, scenarios: list[ErrorScenario], beam_model=None,
                       progress: bool = True, force: bool = False) -> list[PerturbedReport]:
    """Compute and store the perturbed dose of ``scenarios`` for ``spot_file``.

    Parameters
    ----------
    spot_file : a spot file made by ``ipao generate`` (its configuration rebuilds it)
    scenarios : error scenarios (:func:`ipao.dose.uncertainty.scenario_list`)
    beam_model : the machine (default: the packaged one, as ``generate``)
    progress : a tqdm bar over scenarios x phases
    force : recompute scenarios that are already stored

    Returns
    -------
    list of PerturbedReport, one per scenario
    """
    from ..core.store import uncertainty_attrs, uncertainty_file

    todo = [s for s in scenarios if force or uncertainty_attrs(spot_file, s.name) is None]
    out = [PerturbedReport(s.name, uncertainty_file(spot_file, s.name), 0.0, 0, 0, True)
           for s in scenarios if s not in todo]
    if not todo:
        return out
    rb = rebuild_for(spot_file, beam_model)
    out += write_perturbed(spot_file, rb.name, rb.phantom, rb.plan, rb.voxel_index, rb.beam_model,
                           rb.rsp, rb.rel_cutoff, rb.engine, todo, progress)
    order = {s.name: i for i, s in enumerate(scenarios)}
    return sorted(out, key=lambda r: order[r.scenario])


def write_perturbed(spot_file: str | Path, name: str, patient, plan, voxel_index, beam_model,
                    rsp: list, rel_cutoff: float, engine, scenarios: list[ErrorScenario],
                    progress: bool = True) -> list[PerturbedReport]:
    """Compute every scenario's 10 phases for a patient (a phantom, or an imported patient:
    anything :func:`ipao.dose.generate.phase_matrix` takes) and its plan geometry, and store
    them beside ``spot_file``, one sidecar per scenario (written as it is computed)."""
    from ..core.progress import progress_bar as tqdm
    from ..core.provenance import provenance
    from ..core.store import check_room_for_uncertainty, write_uncertainty_dose

    check_room_for_uncertainty(spot_file, len(scenarios))
    bar = tqdm(total=len(scenarios) * N_PHASES, desc=f"perturbed dose {name}", unit="phase",
               disable=not progress)
    n_vox, n_spots = int(np.asarray(voxel_index).size), int(plan.n_spots)
    out = []
    for scen in scenarios:
        t0 = time.perf_counter()
        nnz = [0]

        def phases(scen=scen, nnz=nnz):
            for s in range(N_PHASES):
                mat = phase_matrix(patient, plan, s, voxel_index, beam_model, rsp=rsp[s],
                                   rel_cutoff=rel_cutoff, engine=engine, error=scen)
                nnz[0] += int(mat.nnz)
                bar.set_postfix(scenario=scen.name)
                bar.update(1)
                yield mat
                del mat

        attrs = {**scen.attrs(), **provenance(stage="generate-uncertainty", phantom=name,
                                              dose_engine=str(getattr(engine, "name", engine)),
                                              rel_cutoff=float(rel_cutoff),
                                              beam_model=str(getattr(beam_model, "name", "")))}
        path = write_uncertainty_dose(spot_file, attrs, phases(), n_vox, n_spots)
        out.append(PerturbedReport(scen.name, path, time.perf_counter() - t0, nnz[0],
                                   path.stat().st_size, False))
    bar.close()
    return out
