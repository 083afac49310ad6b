"""The app's built-in demo cases: the head phantom and the phantom skull, generated once and cached.

The cache lives in :func:`misen_app.paths.cache_dir` as ``.npz`` files (int16 HU, uint8 labels,
geometry; zip-deflated at level 1) plus the ground truth as JSON, keyed by the phantom version and
parameters, so a new phantom version regenerates automatically.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from misen_app import paths
from misen_app.core.volume import Volume
from misen_app.pipelines.progress import CancelToken, ProgressFn, report, sub_progress


def demo_head_params():
    """Parameters of the demo head phantom (the defaults: 0.5 mm, 512x512, eyes open)."""
    from misen_app.phantoms.head import HeadPhantomParams

    return HeadPhantomParams()


def _key(kind: str, version: str, params: dict) -> str:
    h = hashlib.sha256(json.dumps({"kind": kind, "version": version, "params": params},
                                  sort_keys=True, default=str).encode()).hexdigest()[:16]
    return f"{kind}_{version}_{h}"


def _remove_stale(kind: str, version: str) -> None:
    """Delete cached cases of ``kind`` made by other phantom versions (each is tens of MB)."""
    for old in paths.cache_dir().glob(f"{kind}_*.npz"):
        if not old.name.startswith(f"{kind}_{version}_"):
            old.unlink(missing_ok=True)


def _save(path: Path, volume: Volume, labels: np.ndarray | None, extras_json: dict) -> None:
    tmp = path.with_name(path.stem + ".tmp.npz")
    arrays = {"hu": np.clip(np.round(volume.array), -32768, 32767).astype(np.int16),
              "voxel_to_lps": volume.voxel_to_lps,
              "extras": np.frombuffer(json.dumps(extras_json).encode(), dtype=np.uint8)}
    if labels is not None:
        arrays["labels"] = labels.astype(np.uint8)
    # an .npz (zip of .npy) deflated at level 1: ~4x smaller than np.savez (the air and the labels
    # compress well), written ~10x faster than np.savez_compressed (level 6), read back by np.load
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1, allowZip64=True) as zf:
        for name, arr in arrays.items():
            with zf.open(name + ".npy", "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.ascontiguousarray(arr), allow_pickle=False)
    tmp.replace(path)


def _load(path: Path):
    with np.load(path) as z:
        hu = z["hu"]
        m = z["voxel_to_lps"]
        labels = z["labels"] if "labels" in z.files else None
        extras = json.loads(bytes(z["extras"]).decode())
    return hu, m, labels, extras


def _cached_case(kind: str, version: str, params, generate, extras_of, progress, cancel, label: str
                 ) -> tuple[Volume, dict[str, Any]]:
    """Read ``kind`` from the cache, or ``generate(params, progress, cancel)`` it, cache it and drop stale
    versions. ``extras_of(phantom)`` gives the JSON-able extras stored beside the arrays."""
    path = paths.cache_dir() / (_key(kind, version, params.to_dict()) + ".npz")
    if path.is_file():
        try:
            report(progress, 0.1, f"reading cached {label}")
            hu, m, labels, ex = _load(path)
            vol = Volume(hu, m, metadata=ex.get("metadata", {}))
            report(progress, 1.0, f"{label} loaded")
            return vol, _extras(ex, labels, path, kind=kind)
        except (OSError, ValueError, KeyError):
            path.unlink(missing_ok=True)
    ph = generate(params, progress=sub_progress(progress, 0.0, 0.9), cancel=cancel)
    report(progress, 0.92, f"caching {label}")
    ex = {"ground_truth": ph.ground_truth, "label_names": {str(k): v for k, v in ph.label_names.items()},
          "metadata": ph.volume.metadata, **extras_of(ph)}
    _save(path, ph.volume, ph.labels, ex)
    _remove_stale(kind, version)
    report(progress, 1.0, f"{label} ready")
    vol = Volume(np.clip(np.round(ph.volume.array), -32768, 32767).astype(np.int16), ph.volume.voxel_to_lps,
                 metadata=dict(ph.volume.metadata))
    return vol, _extras(ex, ph.labels, path, kind=kind)


def load_demo_case(progress: ProgressFn | None = None, cancel: CancelToken | None = None,
                   params=None) -> tuple[Volume, dict[str, Any]]:
    """The demo head phantom as ``(Volume, extras)``; generated on first use, then read from the cache.

    ``extras``: ``ground_truth`` (as ``ground_truth.json``), ``labels`` (uint8 array like the volume),
    ``label_names`` ({int: name}), ``kind`` = ``"head_phantom"``, ``cache_path``.
    """
    from misen_app.phantoms.head import PHANTOM_VERSION, generate_head_phantom

    return _cached_case("head_phantom", PHANTOM_VERSION, params or demo_head_params(), generate_head_phantom,
                        lambda ph: {}, progress, cancel, "demo phantom")


def _extras(ex: dict, labels, path: Path, kind: str = "head_phantom") -> dict[str, Any]:
    out = {"ground_truth": ex["ground_truth"], "labels": labels,
           "label_names": {int(k): v for k, v in ex.get("label_names", {}).items()},
           "kind": kind, "cache_path": str(path)}
    for key in ("markers_ct", "markers_cmm", "marker_ids", "marker_roles"):
        if key in ex:
            out[key] = ex[key]
    return out


def load_skull_case(progress: ProgressFn | None = None, cancel: CancelToken | None = None,
                    ) -> tuple[Volume, dict[str, Any]]:
    """The phantom skull CT (thesis 3.6.7) as ``(Volume, extras)``, cached like the demo head.

    ``extras``: ``ground_truth``, ``labels``, ``label_names``, ``kind`` = ``"skull_phantom"``,
    ``marker_ids``, ``marker_roles``, ``markers_ct`` (N, 3 true CT/LPS centres) and ``markers_cmm``
    (N, 3 coordinate-measuring-machine positions).
    """
    from misen_app.phantoms.skull import SKULL_VERSION, SkullPhantomParams, generate_skull_phantom

    def marker_extras(sk) -> dict[str, Any]:
        return {"markers_ct": sk.markers_ct.tolist(), "markers_cmm": sk.markers_cmm.tolist(),
                "marker_ids": list(sk.marker_ids), "marker_roles": list(sk.marker_roles)}

    return _cached_case("skull_phantom", SKULL_VERSION, SkullPhantomParams(), generate_skull_phantom,
                        marker_extras, progress, cancel, "phantom skull")
