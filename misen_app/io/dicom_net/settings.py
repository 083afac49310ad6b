"""Network settings: our node (AE title, port, bind address, allowed callers, storage folder) and the
remote nodes the user configured (name, AE title, host, port). Stored as JSON in
``<data folder>/network.json`` (atomic save); nothing else is written."""

from __future__ import annotations

import json
import logging
import re
import socket
from dataclasses import asdict, dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)

DEFAULT_AET = "MISEN"
DEFAULT_PORT = 11112
_AET_RE = re.compile(r"^[\x20-\x5b\x5d-\x7e]{1,16}$")  # DICOM AE: 1-16 chars, no backslash or controls


class NetworkSettingsError(ValueError):
    """An AE title, port or caller entry that cannot be used."""


def check_aet(aet: str) -> str:
    a = str(aet).strip()
    if not a or not _AET_RE.match(a):
        raise NetworkSettingsError(f"invalid AE title {aet!r} (1-16 printable characters, no backslash)")
    return a


def check_port(port) -> int:
    try:
        p = int(port)
    except (TypeError, ValueError):
        raise NetworkSettingsError(f"invalid port {port!r}") from None
    if not 1 <= p <= 65535:
        raise NetworkSettingsError(f"port {p} is outside 1-65535")
    return p


@dataclass(frozen=True)
class Caller:
    """An allowed caller: calling AE title and host (``*`` for any host)."""

    aet: str
    host: str = "*"

    @classmethod
    def parse(cls, text: str) -> "Caller":
        t = text.strip()
        if not t:
            raise NetworkSettingsError("empty caller entry")
        aet, _, host = t.partition("@")
        return cls(check_aet(aet), host.strip() or "*")

    def addresses(self) -> set[str] | None:
        """IP addresses this entry allows (None: any)."""
        if self.host == "*":
            return None
        try:
            return {ai[4][0] for ai in socket.getaddrinfo(self.host, None)}
        except OSError:
            log.warning("allowed caller host %r does not resolve", self.host)
            return {self.host}

    def __str__(self) -> str:
        return f"{self.aet}@{self.host}"


def parse_callers(text: str | None) -> list[Caller]:
    """``"AET@HOST,AET2@HOST2"`` -> callers (empty: everyone may call)."""
    return [Caller.parse(t) for t in (text or "").split(",") if t.strip()]


@dataclass
class RemoteNode:
    name: str
    aet: str
    host: str
    port: int

    def __post_init__(self):
        self.aet = check_aet(self.aet)
        self.port = check_port(self.port)
        if not str(self.host).strip():
            raise NetworkSettingsError("a remote node needs a host")
        self.name = str(self.name).strip() or f"{self.aet}@{self.host}"


@dataclass
class NetworkSettings:
    aet: str = DEFAULT_AET
    port: int = DEFAULT_PORT
    bind: str = "0.0.0.0"
    allowed_callers: list[str] = field(default_factory=list)
    storage_dir: str | None = None
    quiet_seconds: float = 3.0
    remote_nodes: list[RemoteNode] = field(default_factory=list)

    def storage_path(self) -> Path:
        if self.storage_dir:
            return Path(self.storage_dir).expanduser()
        from misen_app import paths

        return paths.data_dir() / "dicom" / "received"

    def callers(self) -> list[Caller]:
        return [Caller.parse(c) for c in self.allowed_callers]

    def node(self, name: str) -> RemoteNode:
        for n in self.remote_nodes:
            if n.name == name:
                return n
        raise KeyError(f"no remote node named {name!r}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["remote_nodes"] = [asdict(n) for n in self.remote_nodes]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "NetworkSettings":
        if not isinstance(d, dict):
            raise NetworkSettingsError("network settings must be a JSON object")
        try:
            nodes = [RemoteNode(**{k: n[k] for k in ("name", "aet", "host", "port")})
                     for n in d.get("remote_nodes", [])]
            s = cls(aet=check_aet(d.get("aet", DEFAULT_AET)), port=check_port(d.get("port", DEFAULT_PORT)),
                    bind=str(d.get("bind", "0.0.0.0")), allowed_callers=[str(c) for c in d.get("allowed_callers", [])],
                    storage_dir=d.get("storage_dir") or None, quiet_seconds=float(d.get("quiet_seconds", 3.0)),
                    remote_nodes=nodes)
            s.callers()
        except (KeyError, TypeError, ValueError) as exc:
            raise NetworkSettingsError(f"network settings are invalid: {exc}") from None
        return s


def settings_path() -> Path:
    from misen_app import paths

    return paths.data_dir() / "network.json"


def load_settings() -> NetworkSettings:
    """The saved settings, or the defaults (a broken file is reported in the log and ignored)."""
    p = settings_path()
    if not p.is_file():
        return NetworkSettings()
    try:
        return NetworkSettings.from_dict(json.loads(p.read_text(encoding="utf-8")))
    except (OSError, ValueError) as exc:
        log.warning("network settings %s ignored: %s", p.name, exc)
        return NetworkSettings()


def save_settings(settings: NetworkSettings) -> Path:
    from misen_app.io.atomic import atomic_write_text

    return atomic_write_text(settings_path(), json.dumps(settings.to_dict(), indent=2))
