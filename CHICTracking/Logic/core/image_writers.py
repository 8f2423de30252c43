"""Images out: a volume as NRRD (LPS, Slicer's default) and slices as a DICOM MR series.

What ``simulate`` writes and the tests and benchmarks feed the readers: the geometry is written
exactly (RAS in, LPS on disk, docs/design.md §1), intensities as float32 (NRRD) or as uint16 with a
RescaleSlope (DICOM).
"""
from __future__ import annotations

import datetime
from pathlib import Path

import numpy as np

from .images import ImageVolume
from .transforms import LPS_TO_RAS

MR_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.4"
ENHANCED_MR_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.4.1"


def write_nrrd(volume: ImageVolume, path, compress: bool = True) -> Path:
    """Write a volume as NRRD in LPS (Slicer's default), with the slab thickness recorded."""
    import nrrd
    m = volume.ijk_to_ras
    to_lps = LPS_TO_RAS[:3, :3]
    th = float(np.linalg.norm(volume.slice_to_ras[0][:3, 2]))
    if volume.num_slices == 1 and volume.is_2d:
        data = volume.voxels[0].T
        dirs = [to_lps @ m[:3, 0], to_lps @ m[:3, 1]]
        kinds = ["domain", "domain"]
        thick = [np.nan, th]
    else:
        data = np.transpose(volume.voxels, (2, 1, 0))
        dirs = [to_lps @ m[:3, 0], to_lps @ m[:3, 1], to_lps @ m[:3, 2]]
        kinds = ["domain"] * 3
        thick = [np.nan, np.nan, th]
    hdr = {"space": "left-posterior-superior", "space directions": np.array(dirs),
           "space origin": to_lps @ m[:3, 3], "kinds": kinds, "thicknesses": thick,
           "encoding": "gzip" if compress else "raw"}
    nrrd.write(str(path), data.astype(np.float32), hdr)
    return Path(path)


def _dicom_base(sop_class, study_uid, series_uid, for_uid, number, description):
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    now = datetime.datetime.now()
    ds.SOPClassUID, ds.SOPInstanceUID = sop_class, meta.MediaStorageSOPInstanceUID
    ds.StudyInstanceUID, ds.SeriesInstanceUID, ds.FrameOfReferenceUID = study_uid, series_uid, for_uid
    ds.Modality, ds.PatientName, ds.PatientID = "MR", "CHIC^Phantom", "CHIC0001"
    ds.StudyDate = ds.SeriesDate = ds.ContentDate = ds.AcquisitionDate = now.strftime("%Y%m%d")
    ds.StudyTime = ds.SeriesTime = ds.ContentTime = now.strftime("%H%M%S.%f")
    ds.SeriesNumber, ds.InstanceNumber = 1, number
    ds.SeriesDescription = description
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
    return ds


def _to_uint16(pixels, slope):
    return np.clip(np.round(pixels / slope), 0, 65535).astype(np.uint16)


def _iop_ipp(geom):
    to_lps = LPS_TO_RAS[:3, :3]
    ei = to_lps @ (geom[:3, 0] / np.linalg.norm(geom[:3, 0]))
    ej = to_lps @ (geom[:3, 1] / np.linalg.norm(geom[:3, 1]))
    return [float(x) for x in np.r_[ei, ej]], [float(x) for x in to_lps @ geom[:3, 3]]


def write_dicom_series(slices, folder, series_uid=None, multiframe: bool = False, study_uid=None,
                       description: str = "CHICTracking simulated slices") -> list:
    """Write slices as MR Image Storage files (or one Enhanced MR multi-frame file), their series
    described as `description` (SeriesDescription; `simulate` names it after its options).

    Intensities are stored as uint16 with a RescaleSlope chosen so the largest value keeps 16 bits.
    Returns the written paths.
    """
    from pydicom.uid import generate_uid
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    series_uid = series_uid or generate_uid()
    study_uid = study_uid or generate_uid()
    for_uid = generate_uid()
    peak = max(float(np.max(s.pixels)) for s in slices)
    slope = max(peak / 60000.0, 1e-6)
    paths = []
    if not multiframe:
        for n, s in enumerate(slices, 1):
            ds = _dicom_base(MR_IMAGE_STORAGE, study_uid, series_uid, for_uid, n, description)
            iop, ipp = _iop_ipp(s.ijk_to_ras)
            ds.ImageOrientationPatient, ds.ImagePositionPatient = iop, ipp
            si, sj = s.spacing_mm
            ds.PixelSpacing = [sj, si]
            ds.SliceThickness = s.thickness_mm
            ds.SliceLocation = float(ipp[2])
            ds.Rows, ds.Columns = s.pixels.shape
            ds.RescaleSlope, ds.RescaleIntercept = f"{slope:.10g}", 0
            ds.PixelData = _to_uint16(s.pixels, float(f"{slope:.10g}")).tobytes()
            path = folder / f"slice_{n:04d}.dcm"
            ds.save_as(str(path), enforce_file_format=True)
            paths.append(path)
        return paths
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence
    ds = _dicom_base(ENHANCED_MR_IMAGE_STORAGE, study_uid, series_uid, for_uid, 1, description)
    ds.ImageType = ["ORIGINAL", "PRIMARY", "M", "NONE"]
    ds.NumberOfFrames = len(slices)
    ds.Rows, ds.Columns = slices[0].pixels.shape
    shared = Dataset()
    meas = Dataset()
    si, sj = slices[0].spacing_mm
    meas.PixelSpacing, meas.SliceThickness = [sj, si], slices[0].thickness_mm
    pvt = Dataset()
    pvt.RescaleSlope, pvt.RescaleIntercept, pvt.RescaleType = f"{slope:.10g}", 0, "US"
    shared.PixelMeasuresSequence = Sequence([meas])
    shared.PixelValueTransformationSequence = Sequence([pvt])
    ds.SharedFunctionalGroupsSequence = Sequence([shared])
    frames = []
    for n, s in enumerate(slices, 1):
        g = Dataset()
        iop, ipp = _iop_ipp(s.ijk_to_ras)
        o, p, c = Dataset(), Dataset(), Dataset()
        o.ImageOrientationPatient = iop
        p.ImagePositionPatient = ipp
        c.InStackPositionNumber = n
        g.PlaneOrientationSequence, g.PlanePositionSequence = Sequence([o]), Sequence([p])
        g.FrameContentSequence = Sequence([c])
        frames.append(g)
    ds.PerFrameFunctionalGroupsSequence = Sequence(frames)
    ds.PixelData = np.stack([_to_uint16(s.pixels, float(f"{slope:.10g}")) for s in slices]).tobytes()
    path = folder / "multiframe.dcm"
    ds.save_as(str(path), enforce_file_format=True)
    return [path]
