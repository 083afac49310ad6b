"""DICOM networking (pynetdicom): receive CT from a scanner or PACS, query and retrieve from a PACS.

- :mod:`.settings`: our AE title, port, bind address, allowed callers (``AET@HOST``), storage folder,
  remote nodes; JSON in the app's data folder (``network.json``), saved atomically.
- :mod:`.scp`: :class:`~.scp.StorageSCP` -- Verification (C-ECHO) and Storage SCP. Instances are written
  atomically into ``<storage>/<study>/<series>/``; a series stays "receiving" (listed in the study
  index's ``receiving`` table, not in ``series``) until it has been quiet for a few seconds, then the
  folder is scanned and filed into the study index in one transaction, so a half-received series never
  opens as if complete. Callers not in the allowed list are refused with A-ASSOCIATE-RJ.
- :mod:`.scu`: echo, C-FIND (patient/study/series), C-MOVE (to our SCP) and C-GET with progress and cancel.

pynetdicom does the protocol; only the filing, the caller check and the progress/cancel plumbing are
written here.
"""
