"""Reading a proton PBS RT Ion Plan into ipao's spots and MU, with the checks of what ipao can model.

:func:`read_rt_ion_plan` takes the plan's own spots, order and MU (no spot grid of ipao's, no
filtering): per beam the gantry angle and isocentre, per control-point segment (control point
i to i + 1) the nominal energy, ``ScanSpotPositionMap`` (IEC 61217 beam-limiting-device X, Y
at the isocentre plane -> ipao's BEV y, z, :mod:`ipao.dicom.plan_coordinates`) and
``ScanSpotMetersetWeights``; a spot's MU is its weight times the beam's ``BeamMeterset`` over
its ``FinalCumulativeMetersetWeight``. Consecutive segments of a beam at one energy form one
energy layer. Spots of weight 0 are left out (one note line per control point).

Refused, in one line (:class:`ipao.core.errors.IpaoError`): another SOP Class (an RT Plan of
photons or electrons), radiation other than protons, scan modes other than MODULATED,
blocks, compensators, wedges, boli, range modulators, lateral spreading devices, more than one
range shifter or one that is IN for some layers only, changes or lacks its water-equivalent
thickness or isocentre distance, a patient other than head first supine, non-zero couch,
table-top pitch or roll, gantry pitch or collimator angles, a gantry angle that changes within
a beam, beams with different isocentres, beams without spots, another Frame of Reference or
structure set, energies outside the beam model's table, a spot tune the beam model does not
know (:func:`_check_tune`), repainting, a primary dosimeter unit other than MU, and meterset
weights that do not add up to the cumulative meterset steps (within :data:`METERSET_RTOL`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.errors import IpaoError
from .plan_coordinates import ipao_cm, is_zero_angle, spot_bev_cm
from .rt_plan import (
    FWHM_PER_SIGMA,
    METERSET_RTOL,
    RT_ION_PLAN_STORAGE,
    RT_PLAN_STORAGE,
    SPOT_SIZE_RTOL,
    TUNE_ID,
    IonPlanSpots,
    _pydicom,
)


def _first(item, key, default=None):
    v = getattr(item, key, None)
    return default if v is None or v == "" else v


def _count(beam, number_key: str, seq_key: str) -> int:
    n = _first(beam, number_key, 0)
    seq = getattr(beam, seq_key, None)
    return max(int(n), len(seq) if seq is not None else 0)


def read_rt_ion_plan(path: str | Path, beam_model, frame_uid: str | None = None,
                     rtstruct_uid: str | None = None, isocentre_cm=None) -> IonPlanSpots:
    """An RT Ion Plan as ipao spots and MU (the plan's own spots, order and MU; no filtering).

    ``frame_uid``, ``rtstruct_uid``: the 4DCT's Frame of Reference and structure set the plan
    must be on (None: not checked). ``isocentre_cm``: when given, the plan's isocentre must be
    this point within 0.01 mm. IpaoError (one line) for what ipao cannot model (module
    docstring).
    """
    pydicom = _pydicom()
    p = Path(path)
    try:
        ds = pydicom.dcmread(p)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is one line
        raise IpaoError(f"{p}: not a readable DICOM file ({type(exc).__name__})") from None
    where = str(p)
    sop = str(getattr(ds, "SOPClassUID", ""))
    if sop == RT_PLAN_STORAGE:
        raise IpaoError(f"{where}: an RT Plan (photon or electron) plan; ipao reads proton "
                        "RT Ion Plans (SOP Class 1.2.840.10008.5.1.4.1.1.481.8)")
    if sop != RT_ION_PLAN_STORAGE:
        raise IpaoError(f"{where}: SOP Class {sop or '(none)'} is not an RT Ion Plan")
    fuid = str(_first(ds, "FrameOfReferenceUID", ""))
    if frame_uid is not None and fuid != frame_uid:
        raise IpaoError(f"{where}: Frame of Reference {fuid or '(none)'} is not the 4DCT's "
                        f"({frame_uid}); the plan belongs to another image set")
    refs = getattr(ds, "ReferencedStructureSetSequence", None) or []
    rs_uid = str(refs[0].ReferencedSOPInstanceUID) if refs else ""
    if rtstruct_uid is not None and rs_uid and rs_uid != rtstruct_uid:
        raise IpaoError(f"{where}: the plan references structure set {rs_uid}, not the "
                        f"imported one ({rtstruct_uid})")
    setups = {int(s.PatientSetupNumber): str(_first(s, "PatientPosition", ""))
              for s in getattr(ds, "PatientSetupSequence", None) or []}
    meterset = {}
    for g in getattr(ds, "FractionGroupSequence", None) or []:
        for rb in getattr(g, "ReferencedBeamSequence", None) or []:
            bm = _first(rb, "BeamMeterset")
            if bm is not None:
                meterset[int(rb.ReferencedBeamNumber)] = meterset.get(
                    int(rb.ReferencedBeamNumber), 0.0) + float(bm)
    notes: list[str] = []
    cols = {k: [] for k in ("field", "energy", "y", "z", "mu")}
    gantries, names, isos, shifters, distances = [], [], [], [], []
    lo, hi = beam_model.energy_range_mev
    base = beam_model.with_range_shifter(None) if hasattr(beam_model, "with_range_shifter") \
        else beam_model
    beams = list(getattr(ds, "IonBeamSequence", None) or [])
    if not beams:
        raise IpaoError(f"{where}: the plan has no ion beams")
    for beam in beams:
        number = int(_first(beam, "BeamNumber", 0))
        bname = str(_first(beam, "BeamName", f"beam {number}"))
        bw = f"{where}: beam '{bname}'"
        if str(_first(beam, "TreatmentDeliveryType", "TREATMENT")) != "TREATMENT":
            notes.append(f"{bw}: left out ({beam.TreatmentDeliveryType} beam)")
            continue
        rad = str(_first(beam, "RadiationType", ""))
        if rad != "PROTON":
            raise IpaoError(f"{bw}: radiation type {rad or '(none)'}; ipao models protons only")
        mode = str(_first(beam, "ScanMode", ""))
        if mode not in ("MODULATED", "MODULATED_SPEC"):
            raise IpaoError(f"{bw}: scan mode {mode or '(none)'}; ipao models pencil-beam "
                            "scanning (MODULATED) only")
        for what, nkey, skey in (("block", "NumberOfBlocks", "IonBlockSequence"),
                                 ("compensator", "NumberOfCompensators",
                                  "IonRangeCompensatorSequence"),
                                 ("wedge", "NumberOfWedges", "IonWedgeSequence"),
                                 ("bolus", "NumberOfBoli", "ReferencedBolusSequence"),
                                 ("range modulator", "NumberOfRangeModulators",
                                  "RangeModulatorSequence"),
                                 ("lateral spreading device", "NumberOfLateralSpreadingDevices",
                                  "LateralSpreadingDeviceSequence")):
            if _count(beam, nkey, skey) > 0:
                raise IpaoError(f"{bw}: has a {what}, which ipao's beam model cannot represent")
        if _count(beam, "NumberOfRangeShifters", "RangeShifterSequence") > 1:
            raise IpaoError(f"{bw}: more than one range shifter; ipao's beam model has one")
        position = setups.get(int(_first(beam, "ReferencedPatientSetupNumber", 1)),
                              next(iter(setups.values()), "HFS") if setups else "HFS")
        if position and position != "HFS":
            raise IpaoError(f"{bw}: patient position {position}; ipao models head first "
                            "supine (HFS) only")
        if str(_first(beam, "PrimaryDosimeterUnit", "MU")) != "MU":
            raise IpaoError(f"{bw}: primary dosimeter unit {beam.PrimaryDosimeterUnit}; "
                            "ipao's beam model is calibrated in MU")
        cps = list(getattr(beam, "IonControlPointSequence", None) or [])
        if len(cps) < 2:
            raise IpaoError(f"{bw}: has no spots (fewer than 2 control points)")
        final = float(_first(beam, "FinalCumulativeMetersetWeight", 0.0))
        if number not in meterset:
            raise IpaoError(f"{bw}: no BeamMeterset in the fraction group")
        if final <= 0:
            raise IpaoError(f"{bw}: has no spots (final cumulative meterset weight 0)")
        scale = meterset[number] / final  # MU per meterset weight
        f = len(gantries)
        state = {"energy": None, "gantry": None, "iso": None, "rs": None}
        wet_in, dist = 0.0, None
        cum_prev = None
        seg_state = dict(state)
        for i, cp in enumerate(cps):
            ci = f"{bw}, control point {i}"
            for key, label in (("PatientSupportAngle", "couch (patient support)"),
                               ("TableTopPitchAngle", "table-top pitch"),
                               ("TableTopRollAngle", "table-top roll"),
                               ("GantryPitchAngle", "gantry pitch"),
                               ("BeamLimitingDeviceAngle", "beam-limiting-device (collimator)")):
                v = _first(cp, key)
                if v is not None and not is_zero_angle(v):
                    raise IpaoError(f"{ci}: {label} angle {float(v):g} deg; ipao models "
                                    "coplanar beams with the couch at 0 only")
            g = _first(cp, "GantryAngle")
            if g is not None:
                if state["gantry"] is not None and abs(float(g) - state["gantry"]) > 1e-3:
                    raise IpaoError(f"{ci}: the gantry angle changes within the beam "
                                    f"({state['gantry']:g} -> {float(g):g} deg)")
                state["gantry"] = float(g)
            iso = _first(cp, "IsocenterPosition")
            if iso is not None:
                state["iso"] = np.asarray([float(v) for v in iso])
            e = _first(cp, "NominalBeamEnergy")
            if e is not None:
                state["energy"] = float(e)
            for st in getattr(cp, "RangeShifterSettingsSequence", None) or []:
                setting = str(_first(st, "RangeShifterSetting", "OUT")).upper()
                if setting == "IN":
                    w = _first(st, "RangeShifterWaterEquivalentThickness")
                    d = _first(st, "IsocenterToRangeShifterDistance")
                    if w is None or d is None:
                        raise IpaoError(f"{ci}: range shifter IN without its water-equivalent "
                                        "thickness and isocentre distance; ipao's beam model "
                                        "needs both")
                    state["rs"] = (float(w) / 10.0, float(d) / 10.0)
                else:
                    state["rs"] = (0.0, None)
            cum = _first(cp, "CumulativeMetersetWeight")
            if cum is None:
                raise IpaoError(f"{ci}: no CumulativeMetersetWeight")
            cum = float(cum)
            if cum_prev is not None and cum < cum_prev - METERSET_RTOL * final:
                raise IpaoError(f"{ci}: cumulative meterset weight decreases "
                                f"({cum_prev:g} -> {cum:g})")
            if i > 0:
                # the segment from the previous control point: its spots and weights
                prev = cps[i - 1]
                wts = np.asarray(_first(prev, "ScanSpotMetersetWeights", []), float).ravel()
                step = cum - cum_prev
                if abs(float(wts.sum()) - step) > METERSET_RTOL * max(final, 1e-12):
                    raise IpaoError(
                        f"{bw}, control point {i - 1}: meterset weights add up to "
                        f"{float(wts.sum()):.6g}, not the cumulative step {step:.6g}")
                if wts.size and np.any(wts > 0):
                    pos = np.asarray(_first(prev, "ScanSpotPositionMap", []), float).ravel()
                    if pos.size != 2 * wts.size:
                        raise IpaoError(f"{bw}, control point {i - 1}: {wts.size} weights but "
                                        f"{pos.size // 2} spot positions")
                    if np.any(wts < 0):
                        raise IpaoError(f"{bw}, control point {i - 1}: negative meterset weight")
                    en = seg_state["energy"]
                    if en is None:
                        raise IpaoError(f"{bw}, control point {i - 1}: no NominalBeamEnergy")
                    if en < lo - 1e-6 or en > hi + 1e-6:
                        raise IpaoError(f"{bw}, control point {i - 1}: energy {en:g} MeV outside "
                                        f"beam model '{beam_model.name}' ({lo:g}-{hi:g} MeV)")
                    _check_tune(prev, en, base, f"{bw}, control point {i - 1}")
                    paint = int(_first(prev, "NumberOfPaintings", 1))
                    if paint != 1:
                        raise IpaoError(f"{bw}, control point {i - 1}: {paint} paintings; ipao's "
                                        "delivery model paints each layer once")
                    rs = seg_state["rs"] or (0.0, None)
                    if rs[0] > 0:
                        if wet_in > 0 and (abs(rs[0] - wet_in) > 1e-6
                                           or abs(rs[1] - dist) > 1e-6):
                            raise IpaoError(f"{bw}: the range shifter changes between layers; "
                                            "ipao's beam model has one per field")
                        wet_in, dist = rs
                    elif wet_in > 0:
                        raise IpaoError(f"{bw}: the range shifter is IN for some layers only; "
                                        "ipao's beam model has one per field")
                    y, z = spot_bev_cm(pos)
                    keep = wts > 0
                    if (~keep).any():
                        notes.append(f"{bw}, control point {i - 1}: {int((~keep).sum())} spot(s) "
                                     "of weight 0 left out")
                    n = int(keep.sum())
                    cols["field"].append(np.full(n, f))
                    cols["energy"].append(np.full(n, en))
                    cols["y"].append(y[keep])
                    cols["z"].append(z[keep])
                    cols["mu"].append(wts[keep] * scale)
            seg_state = dict(state)
            cum_prev = cum
        if abs(cum_prev - final) > METERSET_RTOL * final:
            raise IpaoError(f"{bw}: the last control point's cumulative meterset weight "
                            f"{cum_prev:g} is not the final {final:g}")
        last = np.asarray(_first(cps[-1], "ScanSpotMetersetWeights", []), float)
        if last.size and np.any(last > 0):
            raise IpaoError(f"{bw}: the last control point carries meterset weights "
                            "(they must be 0: no segment follows it)")
        if not cols["field"] or not any(np.any(c == f) for c in cols["field"]):
            raise IpaoError(f"{bw}: has no spots")
        if state["gantry"] is None:
            raise IpaoError(f"{bw}: no GantryAngle")
        if state["iso"] is None:
            raise IpaoError(f"{bw}: no IsocenterPosition")
        gantries.append(state["gantry"] % 360.0)
        names.append(bname)
        isos.append(state["iso"])
        shifters.append(wet_in)
        distances.append(dist)
    if not gantries:
        raise IpaoError(f"{where}: no treatment beam")
    iso_mm = isos[0]
    for b, other in enumerate(isos[1:], start=1):
        if np.max(np.abs(other - iso_mm)) > 0.01:
            raise IpaoError(f"{where}: beam '{names[b]}' has another isocentre than beam "
                            f"'{names[0]}'; ipao's fields share one")
    iso_cm = ipao_cm(iso_mm)
    if isocentre_cm is not None and np.max(np.abs(iso_cm - np.asarray(isocentre_cm))) > 1e-3:
        raise IpaoError(f"{where}: isocentre {', '.join(f'{v:g}' for v in iso_mm)} mm is not "
                        "the spot file's")
    dists = {d for d in distances if d is not None}
    if len(dists) > 1:
        raise IpaoError(f"{where}: range shifters at different isocentre distances; ipao's "
                        "plans have one distance")
    fld = np.concatenate(cols["field"]).astype(np.int32)
    energy = np.concatenate(cols["energy"])
    # a layer: consecutive segments of one field at one energy
    new = np.r_[True, (np.diff(fld) != 0) | (np.abs(np.diff(energy)) > 1e-9)]
    layer = (np.cumsum(new) - 1).astype(np.int32)
    return IonPlanSpots(gantry_deg=np.asarray(gantries), isocentre_cm=iso_cm, field=fld,
                        layer=layer, energy_mev=energy, y_cm=np.concatenate(cols["y"]),
                        z_cm=np.concatenate(cols["z"]), mu=np.concatenate(cols["mu"]),
                        range_shifter_wet_cm=np.asarray(shifters, float),
                        range_shifter_distance_cm=float(next(iter(dists), 30.0)),
                        beam_names=names, label=str(_first(ds, "RTPlanLabel", "")),
                        frame_uid=fuid, rtstruct_uid=rs_uid,
                        sop_uid=str(_first(ds, "SOPInstanceUID", "")), notes=notes)


def _check_tune(cp, energy: float, base, where: str) -> None:
    """A spot tune the beam model knows: ipao's own, or a spot size that is the beam model's
    FWHM at ``energy`` within :data:`SPOT_SIZE_RTOL`."""
    tune = str(_first(cp, "ScanSpotTuneID", ""))
    if tune == TUNE_ID:
        return
    fwhm = FWHM_PER_SIGMA * 10.0 * float(base.sigma_air_at(energy))
    size = _first(cp, "ScanningSpotSize")
    if size is not None:
        s = np.asarray(size, float).ravel()
        if s.size and np.all(np.abs(s - fwhm) <= SPOT_SIZE_RTOL * fwhm):
            return
        raise IpaoError(f"{where}: spot tune '{tune}' of {'x'.join(f'{v:g}' for v in s)} mm "
                        f"FWHM at {energy:g} MeV; beam model '{base.name}' has "
                        f"{fwhm:.2f} mm there")
    raise IpaoError(f"{where}: spot tune '{tune}' unknown to beam model '{base.name}' (no "
                    f"ScanningSpotSize to compare with its {fwhm:.2f} mm FWHM at {energy:g} MeV)")
