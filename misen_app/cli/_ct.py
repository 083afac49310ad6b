"""How a CLI command names its CT, the same in every command: a path (``--volume CT`` or a positional
``PATH``: a DICOM folder or file, DICOMDIR, NIfTI/NRRD/MetaImage, or a phantom folder written by
``misen phantom``) and ``--series UID`` (a SeriesInstanceUID or stack id, for a folder that holds several;
default the largest). :func:`add_series_option` adds the option, :func:`load_ct` loads the CT and
:func:`ct_identity` gives its identity, remembered across runs while its files are unchanged
(:mod:`misen_app.io.identity_cache`)."""

from __future__ import annotations

from pathlib import Path

SERIES_HELP = "SeriesInstanceUID or stack id when the folder holds several (default: the largest)"


def ct_path(path) -> Path:
    """``path``, or the DICOM folder of a phantom folder written by ``misen phantom``."""
    p = Path(path)
    if p.is_dir() and (p / "dicom").is_dir() and (p / "ground_truth.json").is_file():
        return p / "dicom"
    return p


def load_ct(path, series: str | None = None):
    """The CT at ``path`` (``series``: a SeriesInstanceUID or stack id when the folder holds several;
    default the largest)."""
    from misen_app.io.loader import load_volume

    return load_volume(ct_path(path), series_uid=series or None)


def ct_identity(path, series: str | None = None):
    """(:class:`~misen_app.model.identity.VolumeIdentity` of the CT at ``path``, whether it came from the
    cache): loaded and hashed only when its files changed since the last call."""
    from misen_app.io.identity_cache import cached_identity

    return cached_identity(ct_path(path), series or None, lambda: load_ct(path, series))


def add_series_option(p, extra: str = "") -> None:
    """``--series UID`` on parser ``p`` (``extra``: what this command does beyond the default)."""
    p.add_argument("--series", default=None, metavar="UID", help=SERIES_HELP[:-1] + (f"; {extra})" if extra else ")"))


def series_needs_volume(args, flag: str = "--volume") -> None:
    """``--series`` without the CT it selects in is a mistake: say so (ValueError, exit 1)."""
    if getattr(args, "series", None) and not getattr(args, flag.lstrip("-").replace("-", "_"), None):
        raise ValueError(f"--series needs {flag} (the folder the series is in)")
