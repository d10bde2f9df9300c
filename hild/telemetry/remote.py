"""Remote control over Zenoh: the ``[remote]`` table, and the Zenoh configs of the rig's and an operator's end.

Off by default. With ``[remote] enabled = true`` the rig's Zenoh session listens only on ``tls/`` endpoints with
mutual TLS (every peer shows a certificate of the rig's CA) and access control that denies everything not
allowed below. Keys (see ``docs/operating.md``, "Remote control"):

``enabled``    serve ``hild/<rig>/ctl/...`` at all (default false: no ctl queryable exists)
``listen``     endpoints, ``tls/HOST:PORT`` only (e.g. ``["tls/192.168.10.5:7447"]``)
``tls_ca``     PEM file of the lab's CA: the only issuer whose certificates are let in
``tls_cert``   PEM file of the rig's certificate (issued by ``tls_ca``; its SAN names the rig's host or IP)
``tls_key``    PEM file of the rig's private key (unencrypted, not readable by every user)
               (none of the three files may be writable by every user)
``operators``  certificate common names allowed to command the rig (letters, digits, ``-_.@``, 1-64 chars)

What the access control allows whom (``<p>`` is the prefix, ``hild`` by default):

=============================  ======================================  ==========================================
subject                        may                                     on
=============================  ======================================  ==========================================
certificate CN ``X`` listed    query (and get the reply)               ``<p>/<rig>/ctl/X/<command>``
in ``operators``
every certificate of the CA    subscribe (the rig puts)                ``<p>/<rig>/telemetry``, ``status``, ``events``
every certificate of the CA    query (and get the reply)               ``<p>/<rig>/query``
everyone                       nothing at all                          ``@/**`` (Zenoh's admin space), and anything
                                                                       not listed here (put, delete, other keys)
=============================  ======================================  ==========================================

**Who** sent a command is the certificate's common name, made structural: an operator may query only under its
own CN's key, so the daemon takes the CN from the key of the query it receives (Zenoh's Python API does not tie a
query to the link it came in on; a query's ``source_info`` is whatever the sender wrote). Zenoh matches a
message's key against a rule by inclusion, so a wildcard over other CNs (``ctl/*/start``) is denied too.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import Field

from hild.configcore import unit
from hild.errors import ConfigError
from hild.tables import Section, check
from hild.telemetry.config import TelemetryConfig, check_endpoint, zenoh_config

if TYPE_CHECKING:
    import zenoh

#: A certificate common name that is also a safe, literal key-expression chunk: no wildcard, no ``$``, no ``/``,
#: no leading ``@`` (a verbatim chunk in Zenoh), at most 64 characters (X.509's upper bound for a CN).
_CN_RE = re.compile(r"[A-Za-z0-9_.-][A-Za-z0-9_.@-]{0,63}")

#: The leaves every certificate of the CA may read (the rig puts them; :mod:`hild.telemetry.publisher`).
READ_LEAVES = ("telemetry", "status", "events")
QUERY_LEAF = "query"
CTL_LEAF = "ctl"
#: Every kind of message Zenoh's access control knows (1.x), for the admin-space deny rule.
ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
)

class RemoteSection(Section):
    """The ``[remote]`` table of a daemon config: remote control over Zenoh with mutual TLS, off by default."""

    enabled: bool = Field(False, description="serve hild/<rig>/ctl/<cn>/<command> queryables")
    listen: tuple[str, ...] = Field(
        (), strict=False, max_length=16, description="endpoints to listen on", json_schema_extra=unit("tls/HOST:PORT")
    )
    tls_ca: str = Field("", max_length=4096, description="the CA's PEM certificate", json_schema_extra=unit("path"))
    tls_cert: str = Field("", max_length=4096, description="the rig's PEM certificate", json_schema_extra=unit("path"))
    tls_key: str = Field("", max_length=4096, description="the rig's PEM private key", json_schema_extra=unit("path"))
    operators: tuple[str, ...] = Field(
        (), strict=False, max_length=256, description="certificate common names allowed to command the rig"
    )


def check_common_name(cn: object, key: str = "remote.operators") -> str:
    """Return ``cn`` if it is a safe key chunk (letters, digits, ``-_.@``, 1-64, not starting with ``@``)."""
    if not isinstance(cn, str) or not _CN_RE.fullmatch(cn):
        raise ConfigError(
            f"{key}: common name {str(cn)[:80]!r} is not 1-64 letters, digits or '-_.@' (not starting with '@')"
        )
    return cn


def ctl_key(rig: str, cn: str, command: str, prefix: str = "hild") -> str:
    """The key an operator with certificate CN ``cn`` queries to send ``command``: ``<p>/<rig>/ctl/<cn>/<cmd>``."""
    return f"{prefix}/{rig}/{CTL_LEAF}/{cn}/{command}"


@dataclass(frozen=True)
class RemoteConfig:
    """Validated ``[remote]`` settings; with ``enabled`` every file is checked (exists, parses, belongs together).

    Paths are kept as given, made absolute (a relative path is read from the daemon's working directory)."""

    enabled: bool = False
    listen: tuple[str, ...] = ()
    tls_ca: str = ""
    tls_cert: str = ""
    tls_key: str = ""
    operators: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        problems: list[str] = []
        for ep in self.listen:
            try:
                check_endpoint(ep, "listen")
            except ConfigError as err:
                problems.append(str(err).replace("telemetry.", "remote."))
                continue
            if not ep.startswith("tls/"):
                problems.append(
                    f"remote.listen: endpoint {ep!r} is not tls/HOST:PORT: remote control listens only with mutual TLS"
                )
        for cn in self.operators:
            try:
                check_common_name(cn)
            except ConfigError as err:
                problems.append(str(err))
        dupes = sorted({cn for cn in self.operators if self.operators.count(cn) > 1})
        if dupes:
            problems.append(f"remote.operators: {', '.join(map(repr, dupes))} listed more than once")
        if self.enabled:
            if not self.listen:
                problems.append("remote.listen: remote control needs at least one tls/HOST:PORT endpoint, got none")
            if not self.operators:
                problems.append("remote.operators: remote control needs at least one operator's common name, got none")
            problems += _check_files(self.tls_ca, self.tls_cert, self.tls_key)
        if problems:
            raise ConfigError("\n  ".join(problems))

    @classmethod
    def from_table(cls, table: Mapping[str, object], source: str = "[remote]") -> RemoteConfig:
        """Validate a ``[remote]`` table (from TOML) and build the config; ConfigError names the key."""
        return cls.of(check(RemoteSection, table, source, "remote").model_dump())

    @classmethod
    def of(cls, v: Mapping[str, object]) -> RemoteConfig:
        """From an already type-checked table (a :class:`RemoteSection` dumped)."""
        return cls(
            enabled=v["enabled"],
            listen=tuple(v["listen"]),
            tls_ca=_absolute(v["tls_ca"]),
            tls_cert=_absolute(v["tls_cert"]),
            tls_key=_absolute(v["tls_key"]),
            operators=tuple(v["operators"]),
        )


def _absolute(path: str) -> str:
    return str(Path(path).absolute()) if path else ""


def _check_files(ca: str, cert: str, key: str) -> list[str]:
    """Every problem with the CA, the rig's certificate and key, each naming the key, the file and what is wrong."""
    from cryptography import x509
    from cryptography.exceptions import UnsupportedAlgorithm
    from cryptography.hazmat.primitives import serialization

    problems: list[str] = []
    datas: dict[str, bytes] = {}
    for name, path in (("tls_ca", ca), ("tls_cert", cert), ("tls_key", key)):
        if not path:
            problems.append(f"remote.{name}: remote control needs it (a PEM file), got none")
            continue
        try:
            datas[name] = Path(path).read_bytes()
            mode = os.stat(path).st_mode & 0o777
        except OSError as err:
            problems.append(f"remote.{name} = {path!r}: cannot be read: {err.strerror}")
            continue
        if mode & 0o002:  # anyone could put their own CA (or certificate and key) in: chmod o-w
            problems.append(f"remote.{name} = {path!r}: writable by every user (mode {mode:04o}): chmod o-w")
        if name == "tls_key" and mode & 0o004:
            problems.append(f"remote.tls_key = {key!r}: readable by every user (mode {mode:04o}): chmod 600 or 640")
    cas: list[Any] = []
    if "tls_ca" in datas:
        try:
            cas = x509.load_pem_x509_certificates(datas["tls_ca"])
        except ValueError as err:
            problems.append(f"remote.tls_ca = {ca!r}: not a PEM certificate: {err}")
        for c in cas:
            try:
                is_ca = c.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
            except x509.ExtensionNotFound:
                is_ca = False
            if not is_ca:
                problems.append(f"remote.tls_ca = {ca!r}: {c.subject.rfc4514_string()} is not a CA (no CA:TRUE)")
    rig_cert = None
    if "tls_cert" in datas:
        try:
            rig_cert = x509.load_pem_x509_certificate(datas["tls_cert"])
        except ValueError as err:
            problems.append(f"remote.tls_cert = {cert!r}: not a PEM certificate: {err}")
    if rig_cert is not None:
        now = dt.datetime.now(dt.UTC)
        if not rig_cert.not_valid_before_utc <= now <= rig_cert.not_valid_after_utc:
            problems.append(
                f"remote.tls_cert = {cert!r}: valid only from {rig_cert.not_valid_before_utc:%Y-%m-%d %H:%M} "
                f"to {rig_cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC, not now"
            )
        if cas and not any(_issued_by(rig_cert, c) for c in cas):
            problems.append(
                f"remote.tls_cert = {cert!r}: {rig_cert.subject.rfc4514_string()} is not issued by the CA of "
                f"remote.tls_ca = {ca!r}"
            )
    if "tls_key" in datas:
        try:
            private = serialization.load_pem_private_key(datas["tls_key"], password=None)
        except TypeError as err:
            problems.append(f"remote.tls_key = {key!r}: encrypted (the daemon reads it unattended): {err}")
        except (ValueError, UnsupportedAlgorithm) as err:
            problems.append(f"remote.tls_key = {key!r}: not a PEM private key: {err}")
        else:
            if rig_cert is not None and _spki(private.public_key()) != _spki(rig_cert.public_key()):
                problems.append(f"remote.tls_key = {key!r}: is not the key of remote.tls_cert = {cert!r}")
    return problems


def _issued_by(cert: Any, ca: Any) -> bool:
    try:
        cert.verify_directly_issued_by(ca)
    except Exception:  # ValueError, TypeError, InvalidSignature: not this issuer
        return False
    return True


def _spki(public_key: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return bytes(public_key.public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo))


def common_name(cert_path: str | os.PathLike[str]) -> str:
    """The (single) common name of a PEM certificate, checked as a key chunk; ConfigError naming the file."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    try:
        cert = x509.load_pem_x509_certificate(Path(cert_path).read_bytes())
    except OSError as err:
        raise ConfigError(f"--cert {str(cert_path)!r}: cannot be read: {err.strerror}") from err
    except ValueError as err:
        raise ConfigError(f"--cert {str(cert_path)!r}: not a PEM certificate: {err}") from err
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if len(names) != 1:
        raise ConfigError(f"--cert {str(cert_path)!r}: has {len(names)} common names, expected one (or pass --cn)")
    return check_common_name(str(names[0].value), f"--cert {str(cert_path)!r}")


# ----- access control --------------------------------------------------------------------------------------------
def _rule(rid: str, messages: Iterable[str], flow: str | list[str], keys: list[str], allow: bool = True) -> dict:
    flows = [flow] if isinstance(flow, str) else flow
    return {
        "id": rid,
        "messages": list(messages),
        "flows": flows,
        "permission": "allow" if allow else "deny",
        "key_exprs": keys,
    }


def access_control(rig: str, operators: Iterable[str], prefix: str = "hild") -> dict[str, object]:
    """The rig session's ``access_control``: deny by default; see the module docstring for what it allows whom.

    Flows are seen from the rig: an operator's query comes in (``ingress``), the reply and the queryable's
    declaration go out (``egress``); a viewer's subscription comes in, the rig's puts go out."""
    base = f"{prefix}/{rig}"
    read = [f"{base}/{leaf}" for leaf in READ_LEAVES]
    info = [f"{base}/{QUERY_LEAF}"]
    rules = [
        _rule("read in", ["declare_subscriber"], "ingress", read),
        _rule("read out", ["put"], "egress", read),
        _rule("info in", ["query"], "ingress", info),
        _rule("info out", ["reply", "declare_queryable"], "egress", info),
        _rule("no admin space", ALL_MESSAGES, ["ingress", "egress"], ["@/**"], allow=False),
    ]
    # "every certificate of the CA": mutual TLS is the only way in (listen is tls/ only), so every TLS link is one
    subjects: list[dict[str, Any]] = [{"id": "certificate of the CA", "link_protocols": ["tls"]}]
    policies: list[dict[str, Any]] = [
        {"id": "viewers", "rules": [r["id"] for r in rules], "subjects": ["certificate of the CA"]}
    ]
    for cn in operators:
        check_common_name(cn)
        own = [f"{base}/{CTL_LEAF}/{cn}/*"]
        rules += [
            _rule(f"ctl in {cn}", ["query"], "ingress", own),
            _rule(f"ctl out {cn}", ["reply", "declare_queryable"], "egress", own),
        ]
        subjects.append({"id": f"operator {cn}", "cert_common_names": [cn], "link_protocols": ["tls"]})
        policies.append(
            {"id": f"operator {cn}", "rules": [f"ctl in {cn}", f"ctl out {cn}"], "subjects": [f"operator {cn}"]}
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def rig_overrides(cfg: RemoteConfig, rig: str, prefix: str = "hild") -> dict[str, str]:
    """Zenoh config overrides (``key: json5``) that make a rig session the remote-control endpoint."""
    if not cfg.enabled:
        raise ConfigError("remote.enabled = false: there is no remote-control endpoint to configure")
    tls = {
        "root_ca_certificate": cfg.tls_ca,
        "enable_mtls": True,
        "listen_certificate": cfg.tls_cert,
        "listen_private_key": cfg.tls_key,
        "connect_certificate": cfg.tls_cert,
        "connect_private_key": cfg.tls_key,
        "verify_name_on_connect": True,
    }
    return {
        "transport/link/tls": json.dumps(tls),
        "access_control": json.dumps(access_control(rig, cfg.operators, prefix)),
    }


def with_remote(tel: TelemetryConfig, cfg: RemoteConfig) -> TelemetryConfig:
    """The telemetry session made the remote-control endpoint too (one session: viewers read telemetry over the
    same mutual TLS): it listens on ``remote.listen`` only, with the rig's TLS and the access control."""
    if not cfg.enabled:
        return tel
    if tel.mode != "peer":
        raise ConfigError(
            f"telemetry.mode = {tel.mode!r}: with remote.enabled = true the rig's session must be a 'peer' that "
            "listens on remote.listen (operators connect to it; through a router they would not be authenticated)"
        )
    bad = [ep for ep in tel.connect if not ep.startswith("tls/")]
    if bad:
        raise ConfigError(
            f"telemetry.connect = {list(tel.connect)}: with remote.enabled = true the rig's session connects "
            f"only over tls/ ({', '.join(bad)} is not)"
        )
    return tel.replace(
        mode="peer",
        listen=cfg.listen,
        extra={**tel.extra, **rig_overrides(cfg, tel.rig, tel.prefix)},
    )


def rig_zenoh_config(cfg: RemoteConfig, rig: str, prefix: str = "hild") -> zenoh.Config:
    """A ``zenoh.Config`` for a rig session of its own that serves remote control (telemetry off)."""
    return zenoh_config("peer", cfg.listen, [], extra=rig_overrides(cfg, rig, prefix))


def client_zenoh_config(
    connect: str,
    ca: str,
    cert: str | None,
    key: str | None,
    timeout_s: float = 1.0,
    extra: Mapping[str, str] | None = None,
) -> zenoh.Config:
    """An operator's (or viewer's) client session to a rig's ``tls/HOST:PORT``, failing within ``timeout_s``."""
    check_endpoint(connect, "connect")
    tls: dict[str, Any] = {"root_ca_certificate": str(Path(ca).absolute())}
    if cert is not None and key is not None:
        tls |= {
            "enable_mtls": True,
            "connect_certificate": str(Path(cert).absolute()),
            "connect_private_key": str(Path(key).absolute()),
        }
    overrides = {
        "transport/link/tls": json.dumps(tls),
        "connect/timeout_ms": str(max(1, round(timeout_s * 1000))),
        **(extra or {}),
    }
    return zenoh_config("client", [], [connect], extra=overrides)


# ----- the operator's end -----------------------------------------------------------------------------------------
def _close_bounded(session: zenoh.Session, timeout_s: float) -> None:
    """Close a session in a daemon thread, waiting at most ``timeout_s`` (Zenoh's close can block on a dead link)."""
    import threading

    t = threading.Thread(target=session.close, name="hild-ctl-close", daemon=True)
    t.start()
    t.join(timeout_s)


def open_client(connect: str, ca: str, cert: str | None, key: str | None, timeout_s: float) -> zenoh.Session:
    """A client session to a rig's ``tls/HOST:PORT``; ``ConnectionError`` within about ``timeout_s`` if none."""
    import zenoh

    try:
        return zenoh.open(client_zenoh_config(connect, ca, cert, key, timeout_s))
    except zenoh.ZError as err:
        raise ConnectionError(
            f"no Zenoh session to {connect} within {timeout_s:g} s: nobody listens there, or the TLS handshake "
            f"failed (a certificate of another CA, or none): {str(err).split(' at ')[0]}"
        ) from err


def request(
    connect: str,
    ca: str,
    cert: str,
    key: str,
    rig: str,
    cn: str,
    doc: Mapping[str, object],
    timeout_s: float = 1.0,
    prefix: str = "hild",
) -> dict[str, object]:
    """One command to a rig over Zenoh with mutual TLS, and its reply (the remote side of ``hild ctl``).

    Sent to the operator's own key ``<p>/<rig>/ctl/<cn>/<command>``. ``ConnectionError`` when no session can be
    opened, ``TimeoutError`` when nobody answers within ``timeout_s`` (no daemon serves remote control there, or
    ``cn`` is not one of its operators: access control drops the query without a word)."""
    check_common_name(cn, "--cn")
    command = str(doc["command"])
    where = ctl_key(rig, cn, command, prefix)
    session = open_client(connect, ca, cert, key, timeout_s)
    try:
        replies = session.get(where, payload=json.dumps(dict(doc)).encode(), timeout=timeout_s)
        for r in replies:
            if r.ok is None:
                raise ConnectionError(f"{where}: the rig answered with an error: {r.err.payload.to_bytes()[:200]!r}")
            try:
                reply = json.loads(r.ok.payload.to_bytes())
            except (UnicodeDecodeError, json.JSONDecodeError) as err:
                raise ConnectionError(f"{where}: the answer is not JSON") from err
            if not isinstance(reply, dict):
                raise ConnectionError(f"{where}: the answer is not a reply object")
            return reply
    finally:
        _close_bounded(session, 1.0)
    raise TimeoutError(
        f"no answer on {where} via {connect} within {timeout_s:g} s: no daemon serves remote control for rig "
        f"{rig!r} there, or {cn!r} is not one of its operators"
    )
