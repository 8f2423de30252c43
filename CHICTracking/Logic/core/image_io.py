"""The public import point for image input and output: every name a front end, a test or a script
needs, re-exported from the module that defines it (``from CHICTracking.Logic.core.image_io import
read_image``). Nothing is defined here; inside ``core`` and ``tracking`` modules import from the
defining module:

- ``images``         SliceImage, ImageVolume, PixelBox, SeriesInfo; image_from_array (numpy in)
- ``image_scan``     scan_images, read_images, read_image: what a file, folder or file list holds
- ``dicom_io``       DICOM in: slices_from_dataset and the checks the C-STORE intake shares
- ``nrrd_io``        NRRD in
- ``limits``         the input limits (docs/design.md §9) and their checks
- ``image_writers``  write_nrrd, write_dicom_series
"""
from __future__ import annotations

from .dicom_io import (
                       check_dicom_inflation,
                       declared_dicom_pixels,
                       frame_dtype,
                       parse_elements,
                       pixel_decode_failure,
                       series_info,
                       slices_from_dataset,
)
from .image_scan import ImageScan, UnreadableInput, read_image, read_images, scan_images
from .image_writers import write_dicom_series, write_nrrd
from .images import ImageVolume, PixelBox, SeriesInfo, SliceImage, image_from_array
from .limits import MAX_IMAGE_FILE_BYTES, MAX_IMAGE_PIXELS, check_declared_pixels, check_file_size
from .nrrd_io import read_nrrd

__all__ = [
    "ImageScan", "ImageVolume", "MAX_IMAGE_FILE_BYTES", "MAX_IMAGE_PIXELS", "PixelBox", "SeriesInfo", "SliceImage",
    "UnreadableInput", "check_declared_pixels", "check_dicom_inflation", "check_file_size", "declared_dicom_pixels",
    "frame_dtype", "image_from_array", "parse_elements", "pixel_decode_failure", "read_image", "read_images",
    "read_nrrd", "scan_images", "series_info", "slices_from_dataset", "write_dicom_series", "write_nrrd",
]
