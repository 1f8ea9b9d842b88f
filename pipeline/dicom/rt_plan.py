"""Proton PBS plans as DICOM RT Ion Plan (SOP Class 1.2.840.10008.5.1.4.1.1.481.8): write and read.

One beam per ipao field, one control-point pair per energy layer (the standard's rule for
scanned beams, PS3.3 C.8.8.25.7): control point ``2k`` holds layer k's nominal energy, its
``ScanSpotPositionMap`` (X, Y of every spot, mm at the isocentre plane in IEC 61217
beam-limiting-device coordinates, :mod:`ipao.dicom.plan_coordinates`) and its
``ScanSpotMetersetWeights`` (MU); control point ``2k + 1`` repeats energy and positions with
all weights 0; ``CumulativeMetersetWeight`` runs from 0 to the beam's MU
(``FinalCumulativeMetersetWeight``), which is also the beam's ``BeamMeterset`` in the fraction
group, so a spot's MU is its weight. Spots are listed in the order ipao delivers them
(field by field, energy high -> low, serpentine rows along X). ``ScanSpotTuneID`` is
:data:`TUNE_ID` and ``ScanningSpotSize`` the beam model's spot FWHM in air at the isocentre;
``NumberOfPaintings`` 1. A field with a range shifter gets a ``RangeShifterSequence`` item and
``RangeShifterSettingsSequence`` (IN, water-equivalent thickness, isocentre distance) on each
layer's first control point.

The writer refuses (one line, nothing written) spots a delivery system would refuse: MU
below the experiment's minimum spot weight, energies outside the beam model's table. The
reader, with its checks of what ipao can model, is :mod:`ipao.dicom.rt_plan_read`.
"""

from __future__ import annotations

import datetime
from dataclasses import dataclass, field

import numpy as np

from ..core.errors import IpaoError
from .export import _common, _file_meta, _pydicom, _uid
from .plan_coordinates import patient_mm, spot_map_mm

RT_ION_PLAN_STORAGE = "1.2.840.10008.5.1.4.1.1.481.8"
RT_PLAN_STORAGE = "1.2.840.10008.5.1.4.1.1.481.5"
RT_STRUCTURE_SET_STORAGE = "1.2.840.10008.5.1.4.1.1.481.3"
#: The spot tune ipao writes: the beam model's spot (``ScanningSpotSize`` its FWHM in air).
TUNE_ID = "ipao"
#: A foreign tune is accepted when its ``ScanningSpotSize`` is the beam model's FWHM within this.
SPOT_SIZE_RTOL = 0.10
#: Meterset weights must add up to the cumulative meterset steps within this (relative to the
#: beam's meterset; decimal strings carry 16 characters, weights are 32-bit floats).
METERSET_RTOL = 1e-4
FWHM_PER_SIGMA = 2.0 * np.sqrt(2.0 * np.log(2.0))
#: Virtual source-axis distance written (mm, X and Y); the engine's beams are parallel.
VSAD_MM = (2000.0, 2000.0)


@dataclass
class IonPlanSpots:
    """A PBS plan in ipao's terms (spots in delivery order).

    Attributes
    ----------
    gantry_deg : (n_fields,) float
    isocentre_cm : (3,) float, ipao patient coordinates
    field, layer : (n,) int32
        Field index and global energy-layer index (non-decreasing).
    energy_mev, y_cm, z_cm, mu : (n,) float64
        Nominal energy, BEV position at the isocentre plane (y along IEC X_b, z along Y_b),
        MU per fraction.
    range_shifter_wet_cm : (n_fields,) float
        Range shifter per field, cm water-equivalent (0: none).
    range_shifter_distance_cm : float
        Range shifter's downstream face to the isocentre, cm.
    beam_names : list of str
    notes : list of str
        What the reader left out or chose (one line each).
    """

    gantry_deg: np.ndarray
    isocentre_cm: np.ndarray
    field: np.ndarray
    layer: np.ndarray
    energy_mev: np.ndarray
    y_cm: np.ndarray
    z_cm: np.ndarray
    mu: np.ndarray
    range_shifter_wet_cm: np.ndarray
    range_shifter_distance_cm: float = 30.0
    beam_names: list[str] = field(default_factory=list)
    label: str = ""
    frame_uid: str = ""
    rtstruct_uid: str = ""
    sop_uid: str = ""
    notes: list[str] = field(default_factory=list)

    @property
    def n_spots(self) -> int:
        return int(self.field.size)


@dataclass
class DicomContext:
    """Who and where a written object belongs to: the 4DCT's patient, study, Frame of
    Reference and structure set (no person's name: an import's patient is named as its CT)."""

    patient_name: str
    patient_id: str
    study_uid: str
    frame_uid: str
    rtstruct_uid: str
    identity: str            # mixed into the new objects' UIDs
    study_id: str = "ipao"
    patient_position: str = "HFS"


def uid(*parts) -> str:
    """A reproducible UID of ``parts`` (as :mod:`ipao.dicom.export` derives its UIDs)."""
    return _uid(_pydicom(), *parts)


def ds_value(v: float):
    """A decimal string of ``v`` (at most 16 characters, as many digits as fit)."""
    return _pydicom().valuerep.DSfloat(float(v), auto_format=True)


def common_module(ds, ctx: DicomContext, modality: str, series_uid: str, series_number: int,
                  description: str, now: datetime.datetime) -> None:
    """Patient, General Study, RT Series / General Series, Frame of Reference, General
    Equipment and SOP Common attributes shared by the written objects (the 4DCT export's,
    with the patient ID and study ID of the context)."""
    _common(_pydicom(), ds, ctx.patient_name, ctx.study_uid, ctx.frame_uid, modality,
            series_uid, series_number, description, now)
    del ds.StudyDescription  # the CT's study is described by the CT
    ds.PatientID = ctx.patient_id
    ds.StudyID = ctx.study_id
    ds.OperatorsName = ""
    ds.InstanceCreationDate = now.strftime("%Y%m%d")
    ds.InstanceCreationTime = now.strftime("%H%M%S")


def file_meta(sop_class: str, sop_uid: str):
    return _file_meta(_pydicom(), sop_class, sop_uid)


def float32_up(w: np.ndarray) -> np.ndarray:
    """``w`` as the nearest 32-bit floats not below it (``ScanSpotMetersetWeights`` is FL):
    a spot at the minimum MU stays at or above it when read back; at most 1 ulp (1.2e-7
    relative) more."""
    w32 = np.asarray(w, np.float64).astype(np.float32)
    low = w32.astype(np.float64) < w
    w32[low] = np.nextafter(w32[low], np.float32(np.inf))
    return w32.astype(np.float64)


def check_deliverable(plan: IonPlanSpots, beam_model, min_mu: float, what: str) -> None:
    """IpaoError (one line) if a spot's MU is below ``min_mu`` (or not finite) or an energy
    lies outside the beam model's table."""
    mu = np.asarray(plan.mu, float)
    bad = ~np.isfinite(mu) | (mu < float(min_mu) * (1.0 - 1e-9))
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise IpaoError(
            f"{what}: {int(bad.sum())} spot(s) below the minimum spot weight of {min_mu:g} MU "
            f"(spot {k}: {mu[k]:.6g} MU, field {int(plan.field[k])}, {plan.energy_mev[k]:.3f} "
            "MeV); a delivery system would refuse them")
    lo, hi = beam_model.energy_range_mev
    e = np.asarray(plan.energy_mev, float)
    out = (e < lo - 1e-6) | (e > hi + 1e-6) | ~np.isfinite(e)
    if out.any():
        k = int(np.flatnonzero(out)[0])
        raise IpaoError(f"{what}: energy {e[k]:.4g} MeV (spot {k}) outside beam model "
                        f"'{beam_model.name}' ({lo:g}-{hi:g} MeV)")


def build_rt_ion_plan(plan: IonPlanSpots, ctx: DicomContext, label: str, beam_model,
                      min_mu: float, sop_uid: str, series_uid: str, description: str = "",
                      machine: str = "ipao", now: datetime.datetime | None = None):
    """The RT Ion Plan dataset of ``plan`` (module docstring); checked by
    :func:`check_deliverable` first."""
    pydicom = _pydicom()
    Dataset, Sequence = pydicom.dataset.Dataset, pydicom.sequence.Sequence
    check_deliverable(plan, beam_model, min_mu, f"plan '{label}'")
    now = now or datetime.datetime.now(datetime.UTC)
    ds = Dataset()
    ds.file_meta = file_meta(RT_ION_PLAN_STORAGE, sop_uid)
    ds.SOPClassUID = RT_ION_PLAN_STORAGE
    ds.SOPInstanceUID = sop_uid
    common_module(ds, ctx, "RTPLAN", series_uid, 200, description or f"ipao plan {label}", now)
    ds.InstanceNumber = 1
    # RT General Plan
    ds.RTPlanLabel = label[:16]
    ds.RTPlanName = label[:64]
    ds.RTPlanDescription = description[:1024]
    ds.RTPlanDate = now.strftime("%Y%m%d")
    ds.RTPlanTime = now.strftime("%H%M%S")
    ds.RTPlanGeometry = "PATIENT"
    ref = Dataset()
    ref.ReferencedSOPClassUID = RT_STRUCTURE_SET_STORAGE
    ref.ReferencedSOPInstanceUID = ctx.rtstruct_uid
    ds.ReferencedStructureSetSequence = Sequence([ref])
    # RT Patient Setup
    setup = Dataset()
    setup.PatientSetupNumber = 1
    setup.PatientPosition = ctx.patient_position
    setup.SetupTechnique = "ISOCENTRIC"
    ds.PatientSetupSequence = Sequence([setup])
    # Approval
    ds.ApprovalStatus = "UNAPPROVED"

    iso_mm = patient_mm(plan.isocentre_cm)
    base = beam_model.with_range_shifter(None) if hasattr(beam_model, "with_range_shifter") \
        else beam_model
    beams, refs = Sequence(), Sequence()
    for f, gantry in enumerate(np.asarray(plan.gantry_deg, float)):
        idx = np.flatnonzero(plan.field == f)
        if idx.size == 0:
            continue  # a field the plan does not use (every spot filtered out)
        wet = float(plan.range_shifter_wet_cm[f]) if len(plan.range_shifter_wet_cm) else 0.0
        beam = Dataset()
        beam.BeamNumber = f + 1
        beam.BeamName = (plan.beam_names[f] if f < len(plan.beam_names) else f"F{f} G{gantry:g}")[:64]
        beam.BeamDescription = f"ipao field {f}, gantry {gantry:g} deg"
        beam.BeamType = "STATIC"
        beam.RadiationType = "PROTON"
        beam.TreatmentMachineName = machine
        beam.PrimaryDosimeterUnit = "MU"
        beam.TreatmentDeliveryType = "TREATMENT"
        beam.ScanMode = "MODULATED"
        beam.VirtualSourceAxisDistances = list(VSAD_MM)
        beam.ReferencedPatientSetupNumber = 1
        beam.NumberOfWedges = 0
        beam.NumberOfCompensators = 0
        beam.NumberOfBoli = 0
        beam.NumberOfBlocks = 0
        beam.NumberOfRangeModulators = 0
        beam.NumberOfLateralSpreadingDevices = 0
        beam.NumberOfRangeShifters = 1 if wet > 0 else 0
        beam.PatientSupportType = "TABLE"
        if wet > 0:
            rs = Dataset()
            rs.RangeShifterNumber = 1
            rs.RangeShifterID = f"RS{10 * wet:g}mm"[:16]
            rs.RangeShifterType = "BINARY"
            beam.RangeShifterSequence = Sequence([rs])
        cps = Sequence()
        cum = 0.0
        layers = np.unique(plan.layer[idx])
        for k, lay in enumerate(layers):
            s = idx[plan.layer[idx] == lay]
            energy = float(plan.energy_mev[s[0]])
            pos = [float(v) for v in spot_map_mm(plan.y_cm[s], plan.z_cm[s])]
            w = float32_up(np.asarray(plan.mu[s], float))
            for half in (0, 1):
                cp = Dataset()
                cp.ControlPointIndex = 2 * k + half
                cp.NominalBeamEnergy = ds_value(energy)
                cp.CumulativeMetersetWeight = ds_value(cum)
                if k == 0 and half == 0:
                    cp.GantryAngle = ds_value(gantry)
                    cp.GantryRotationDirection = "NONE"
                    cp.GantryPitchAngle = 0.0
                    cp.GantryPitchRotationDirection = "NONE"
                    cp.BeamLimitingDeviceAngle = ds_value(0.0)
                    cp.BeamLimitingDeviceRotationDirection = "NONE"
                    cp.PatientSupportAngle = ds_value(0.0)
                    cp.PatientSupportRotationDirection = "NONE"
                    cp.TableTopPitchAngle = 0.0
                    cp.TableTopPitchRotationDirection = "NONE"
                    cp.TableTopRollAngle = 0.0
                    cp.TableTopRollRotationDirection = "NONE"
                    cp.IsocenterPosition = [ds_value(v) for v in iso_mm]
                    cp.TableTopVerticalPosition = ""
                    cp.TableTopLongitudinalPosition = ""
                    cp.TableTopLateralPosition = ""
                    cp.SnoutPosition = None
                cp.ScanSpotTuneID = TUNE_ID
                cp.NumberOfScanSpotPositions = int(s.size)
                cp.ScanSpotReorderingAllowed = "NO"
                cp.ScanSpotPositionMap = pos
                cp.ScanSpotMetersetWeights = ([float(v) for v in w] if half == 0
                                              else [0.0] * int(s.size))
                fwhm = FWHM_PER_SIGMA * 10.0 * float(base.sigma_air_at(energy))
                cp.ScanningSpotSize = [fwhm, fwhm]
                cp.NumberOfPaintings = 1
                if wet > 0 and half == 0:
                    st = Dataset()
                    st.RangeShifterSetting = "IN"
                    st.ReferencedRangeShifterNumber = 1
                    st.IsocenterToRangeShifterDistance = 10.0 * float(plan.range_shifter_distance_cm)
                    st.RangeShifterWaterEquivalentThickness = 10.0 * wet
                    cp.RangeShifterSettingsSequence = Sequence([st])
                cps.append(cp)
                if half == 0:
                    cum += float(w.sum())
        # the last control point's cumulative weight is the beam's meterset exactly
        final = ds_value(cum)
        cps[-1].CumulativeMetersetWeight = final
        beam.FinalCumulativeMetersetWeight = final
        beam.NumberOfControlPoints = len(cps)
        beam.IonControlPointSequence = cps
        beams.append(beam)
        rb = Dataset()
        rb.ReferencedBeamNumber = f + 1
        rb.BeamMeterset = final
        refs.append(rb)
    if not beams:
        raise IpaoError(f"plan '{label}': no spot has a weight; nothing to write")
    ds.IonBeamSequence = beams
    group = Dataset()
    group.FractionGroupNumber = 1
    group.NumberOfFractionsPlanned = 1
    group.NumberOfBeams = len(beams)
    group.NumberOfBrachyApplicationSetups = 0
    group.ReferencedBeamSequence = refs
    ds.FractionGroupSequence = Sequence([group])
    return ds
