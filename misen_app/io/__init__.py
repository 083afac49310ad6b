"""Readers: DICOM (folders, DICOMDIR, single and multi-frame files), NIfTI/NRRD/MetaImage -> Volume."""
