"""Remote control over Zenoh with mutual TLS and access control, all on loopback (a free port per test, multicast
scouting off): the operator's certificate starts a program and the audit names its CN; a viewer's certificate,
a certificate of another CA, no certificate and plain tcp/ are refused and nothing reaches the mailbox; every
subject against every key the rig exposes; remote control off means no ctl queryable at all; a config with remote
control but no TLS, no CA or no operators is refused naming the key."""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import os
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from hypothesis import given
from hypothesis import strategies as st

from hild.cli import main
from hild.daemon.commands import Command, Mailbox, OpState, Reply, decide
from hild.daemon.config import config_from_dict
from hild.daemon.ctlsocket import MAX_LINE, ControlPlane
from hild.daemon.remote import open_remote_control
from hild.errors import ConfigError
from hild.telemetry.config import TelemetryConfig, zenoh_config
from hild.telemetry.publisher import TelemetryPublisher
from hild.telemetry.remote import (
    RemoteConfig,
    access_control,
    check_common_name,
    client_zenoh_config,
    common_name,
    ctl_key,
    open_client,
    with_remote,
)
from hild.telemetry.synthetic import synthetic_row
from tests.ctl_support import FakeQuery, FakeSession
from tests.telemetry_support import free_port
from tests.tls_support import Authority, Identity

RIG = "rig1"
OPERATORS = ("op1", "op2")
NO_REPLY_S = 0.5  # how long a query that must stay unanswered is given


@dataclasses.dataclass
class Pki:
    ca: Path
    rig: Identity
    op1: Identity
    op2: Identity
    viewer: Identity
    forged: Identity  # CN op1, issued by another CA
    other: Authority
    lab: Authority


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    d = tmp_path_factory.mktemp("pki")
    lab, other = Authority(d / "lab", "lab-ca"), Authority(d / "other", "other-ca")
    return Pki(
        ca=lab.path,
        rig=lab.issue("localhost", "rig"),
        op1=lab.issue("op1"),
        op2=lab.issue("op2"),
        viewer=lab.issue("viewer1"),
        forged=other.issue("op1", "forged-op1"),
        other=other,
        lab=lab,
    )


def remote_cfg(pki: Pki, port: int, **changes: Any) -> RemoteConfig:
    values: dict[str, Any] = {
        "enabled": True,
        "listen": (f"tls/localhost:{port}",),
        "tls_ca": str(pki.ca),
        "tls_cert": str(pki.rig.cert),
        "tls_key": str(pki.rig.key),
        "operators": OPERATORS,
    }
    return RemoteConfig(**{**values, **changes})


@dataclasses.dataclass
class Rig:
    """The daemon's side: one mutual-TLS session for telemetry and remote control, a mailbox and a fake loop."""

    endpoint: str
    pub: TelemetryPublisher
    box: Mailbox
    taken: list[tuple[str, Command, Any]]
    refused: list[tuple[str, str, str]]


def _wait(cond: Any, timeout_s: float = 5.0) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(0.01)
    return False


@pytest.fixture
def rig(pki: Pki) -> Iterator[Rig]:
    port = free_port()
    cfg = remote_cfg(pki, port)
    pub = TelemetryPublisher(with_remote(TelemetryConfig(rig=RIG, batch_cycles=1), cfg))
    box = Mailbox()
    taken: list[tuple[str, Command, Any]] = []
    refused: list[tuple[str, str, str]] = []

    def validate(cmd: Command, doc: dict[str, Any]) -> Any:
        if "program" in doc and doc["program"] != "demo":
            raise ConfigError(f"program {doc['program']!r}: no such program")
        return doc.get("program")

    plane = ControlPlane(box, validate, lambda: {"rig": RIG}, lambda: "READY", lambda *a: refused.append(a))
    remote = open_remote_control(cfg, RIG, plane, telemetry=pub)
    assert remote is not None
    stop = threading.Event()

    def loop() -> None:  # the loop's side: a command from the mailbox, then the cycle's telemetry work
        while not stop.is_set():
            req = box.poll()
            if req is not None:
                taken.append((req.who, req.command, req.argument))
                why = decide(req.command, OpState.READY)
                req.answer(Reply(why is None, why or f"{req.text} accepted", "READY"))
            pub.service()
            stop.wait(0.001)

    t = threading.Thread(target=loop, name="fake-loop")
    t.start()
    try:
        yield Rig(f"tls/localhost:{port}", pub, box, taken, refused)
    finally:
        remote.close()
        stop.set()
        t.join()
        pub.close()


def client(rig: Rig, who: Identity) -> Any:
    return open_client(rig.endpoint, str(who.ca), str(who.cert), str(who.key), 2.0)


def ask(session: Any, key: str, payload: bytes | None = None, timeout_s: float = 2.0) -> list[Any]:
    """Every OK reply (payload parsed as JSON when it is) to one get."""
    out = []
    for r in session.get(key, payload=payload, timeout=timeout_s):
        if r.ok is not None:
            raw = r.ok.payload.to_bytes()
            try:
                out.append(json.loads(raw))
            except (UnicodeDecodeError, json.JSONDecodeError):
                out.append(raw)
    return out


def ctl(pki: Pki, who: Identity | None, rig: Rig, *args: str, cn: str | None = None) -> list[str]:
    base = ["ctl", "--zenoh-connect", rig.endpoint, "--ca", str(pki.ca), "--rig", RIG, "--timeout", "1"]
    if who is not None:
        base += ["--cert", str(who.cert), "--key", str(who.key)]
    if cn is not None:
        base += ["--cn", cn]
    return base + list(args)


# ----- accepted ----------------------------------------------------------------------------------------------------
def test_the_operator_certificate_starts_a_program_and_the_audit_names_its_cn(
    pki: Pki, rig: Rig, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(ctl(pki, pki.op1, rig, "start", "demo")) == 0
    assert "start: accepted: start demo accepted (state READY)" in capsys.readouterr().out
    assert rig.taken == [("cert CN op1 (zenoh)", Command.START, "demo")]
    assert main(ctl(pki, pki.op2, rig, "--json", "hold")) == 1  # the loop's table decides, as for the socket
    reply = json.loads(capsys.readouterr().out)
    assert reply == {"accepted": False, "reason": "nothing is moving", "state": "READY", "who": "cert CN op2 (zenoh)"}
    assert main(ctl(pki, pki.op1, rig, "--json", "status")) == 0
    assert json.loads(capsys.readouterr().out)["status"] == {"rig": RIG}
    assert [t[:2] for t in rig.taken] == [("cert CN op1 (zenoh)", Command.START), ("cert CN op2 (zenoh)", Command.HOLD)]
    assert rig.refused == []


def test_the_cn_is_the_certificates_not_the_requests(pki: Pki, rig: Rig) -> None:
    """A payload naming someone else changes nothing (a request carries no ``who``: refused, naming the key):
    who is the CN of the key the certificate may query."""
    s = client(rig, pki.op1)
    try:
        doc = {"command": "abort", "who": "cert CN op2 (zenoh)"}
        [refused] = ask(s, ctl_key(RIG, "op1", "abort"), json.dumps(doc).encode())
        [reply] = ask(s, ctl_key(RIG, "op1", "abort"), json.dumps({"command": "abort"}).encode())
    finally:
        s.close()
    assert not refused["accepted"] and "key 'who' is not one of" in refused["reason"]
    assert refused["who"] == "cert CN op1 (zenoh)" and rig.refused[-1][0] == "cert CN op1 (zenoh)"
    assert reply["accepted"] and reply["who"] == "cert CN op1 (zenoh)"
    assert rig.taken == [("cert CN op1 (zenoh)", Command.ABORT, None)]


# ----- refused: nothing reaches the mailbox -----------------------------------------------------------------------
def test_a_viewer_certificate_is_refused_without_a_word_and_nothing_changes(
    pki: Pki, rig: Rig, capsys: pytest.CaptureFixture[str]
) -> None:
    t0 = time.monotonic()
    assert main(ctl(pki, pki.viewer, rig, "start", "demo")) == 3
    elapsed = time.monotonic() - t0
    err = capsys.readouterr().err
    assert "no answer on hild/rig1/ctl/viewer1/start" in err and "'viewer1' is not one of its operators" in err
    assert elapsed < 2.5, elapsed
    # a viewer claiming an operator's CN: its certificate says viewer1, so the access control drops it
    assert main(ctl(pki, pki.viewer, rig, "start", "demo", cn="op1")) == 3
    assert rig.taken == [] and rig.box.submitted == 0 and rig.refused == []


def test_a_certificate_of_another_ca_is_refused_at_the_handshake(
    pki: Pki, rig: Rig, capsys: pytest.CaptureFixture[str]
) -> None:
    assert common_name(pki.forged.cert) == "op1"  # the same CN as the operator's: only the CA tells them apart
    t0 = time.monotonic()
    assert main(ctl(pki, pki.forged, rig, "start", "demo")) == 3
    assert time.monotonic() - t0 < 3.0
    assert "TLS handshake failed" in capsys.readouterr().err
    # trusting the other CA on the client's side does not help: the rig checks the client's certificate
    with pytest.raises(ConnectionError):
        open_client(rig.endpoint, str(pki.other.path), str(pki.forged.cert), str(pki.forged.key), 1.0)
    assert rig.taken == [] and rig.box.submitted == 0 and rig.refused == []


def test_no_certificate_is_refused_at_the_handshake(pki: Pki, rig: Rig) -> None:
    with pytest.raises(ConnectionError, match="TLS handshake failed"):
        open_client(rig.endpoint, str(pki.ca), None, None, 1.0)
    assert rig.taken == [] and rig.box.submitted == 0


def test_plain_tcp_is_refused(pki: Pki, rig: Rig, capsys: pytest.CaptureFixture[str]) -> None:
    tcp = rig.endpoint.replace("tls/", "tcp/")
    args = ctl(pki, pki.op1, rig, "start", "demo")
    args[args.index(rig.endpoint)] = tcp
    assert main(args) == 2  # hild ctl does not even try
    assert "mutual TLS only" in capsys.readouterr().err
    c = zenoh_config("client", [], [tcp], extra={"connect/timeout_ms": "1000"})
    with pytest.raises(zenoh.ZError):  # and a plain Zenoh session to the same port gets no session at all
        zenoh.open(c)
    assert rig.taken == [] and rig.box.submitted == 0


def test_bad_queries_of_an_operator_are_refused_with_the_reason_and_recorded(pki: Pki, rig: Rig) -> None:
    s = client(rig, pki.op1)
    try:
        [r1] = ask(s, ctl_key(RIG, "op1", "fly"))
        [r2] = ask(s, ctl_key(RIG, "op1", "start"), b'{"command": "abort"}')
        [r3] = ask(s, ctl_key(RIG, "op1", "start"), b"not json")
        [r4] = ask(s, ctl_key(RIG, "op1", "start"), b"x" * (MAX_LINE + 1))
        [r5] = ask(s, ctl_key(RIG, "op1", "watch"))
        [r6] = ask(s, ctl_key(RIG, "op1", "load"), b'{"command": "load", "program": "../etc/passwd"}')
    finally:
        s.close()
    assert "is not hild/rig1/ctl/op1/<command>" in r1["reason"]
    assert r2["reason"] == "the request says 'abort' but the key says 'start'"
    assert "not JSON" in r3["reason"] and "longer than 65536" in r4["reason"]
    assert "subscribe to hild/rig1/events" in r5["reason"]
    assert "no such program" in r6["reason"]
    assert all(not r["accepted"] and r["who"] == "cert CN op1 (zenoh)" for r in (r1, r2, r3, r4, r5, r6))
    assert rig.taken == [] and rig.box.submitted == 0
    assert [(who, cmd) for who, cmd, _ in rig.refused] == [
        ("cert CN op1 (zenoh)", c) for c in ("?", "start", "start", "start", "watch", "load")
    ]


# ----- every subject against every key ----------------------------------------------------------------------------
def _receives(session: Any, rig: Rig, key: str) -> bool:
    """Whether a subscriber of ``session`` on ``key`` gets the rig's puts (:func:`_receive_all` of one)."""
    return _receive_all({key: (session, key)}, rig)[key]


def _receive_all(subscriptions: dict[str, tuple[Any, str]], rig: Rig) -> dict[str, bool]:
    """Whether each subscriber (name -> its session and key) gets the rig's puts (an event, a status, a telemetry
    row), all declared at once.

    The rig puts all three every 50 ms until each has one, for 1.8 s at most (the declaration's way to the rig,
    0.3 s, and 1.5 s more): an allowed subscription answers as soon as it is declared, a refused one is put to
    through the whole window, the same window for every one of them."""
    subs = {name: session.declare_subscriber(key, zenoh.handlers.FifoChannel(256))
            for name, (session, key) in subscriptions.items()}  # fmt: skip
    got = dict.fromkeys(subs, False)

    def any_new() -> bool:
        for name, sub in subs.items():
            if not got[name] and sub.try_recv() is not None:
                got[name] = True
        return all(got.values())

    try:
        t_end = time.monotonic() + 0.3 + 1.5
        while time.monotonic() < t_end:
            rig.pub.event("probe", "hello")
            rig.pub.status({"state": "READY"})
            assert rig.pub.ring is not None
            rig.pub.ring.write_values(*synthetic_row(1, 1e-3))
            if _wait(any_new, 0.05):
                break
        return got
    finally:
        for sub in subs.values():
            sub.undeclare()


def test_every_subject_against_every_key(pki: Pki, rig: Rig) -> None:
    rig_zid = str(rig.pub.session.zid())
    sink: list[str] = []

    def spied(sample: Any) -> None:  # what gets in from outside (the rig's own puts are seen here too)
        if sample.kind == zenoh.SampleKind.DELETE or sample.payload.to_bytes() == b"injected":
            sink.append(str(sample.key_expr))

    spy = rig.pub.session.declare_subscriber("**", spied)
    seen: dict[tuple[str, str], bool] = {}
    try:
        for who in (pki.op1, pki.op2, pki.viewer):
            s = client(rig, who)
            try:
                for cn in (*OPERATORS, "viewer1"):
                    seen[who.cn, f"query ctl/{cn}"] = bool(ask(s, ctl_key(RIG, cn, "status"), timeout_s=NO_REPLY_S))
                for wild in ("ctl/*/status", "ctl/**", "**", "*/status"):
                    seen[who.cn, f"query {wild}"] = bool(ask(s, f"hild/{RIG}/{wild}", timeout_s=NO_REPLY_S))
                seen[who.cn, "query query"] = bool(ask(s, f"hild/{RIG}/query"))
                seen[who.cn, "query @"] = bool(ask(s, f"@/{rig_zid}/**", timeout_s=NO_REPLY_S))
                for leaf in ("telemetry", "status", "events"):
                    seen[who.cn, f"subscribe {leaf}"] = _receives(s, rig, f"hild/{RIG}/{leaf}")
                for leaf in ("telemetry", "events", f"ctl/{who.cn}/start"):
                    s.put(f"hild/{RIG}/{leaf}", b"injected")
                s.delete(f"hild/{RIG}/status")
                time.sleep(0.2)
                seen[who.cn, "put"] = bool(sink)
            finally:
                s.close()
        # ``**`` from a session of its own: a session's leaf subscriptions may not be undeclared at the router yet
        # (a busy host), and a sample routed to the session for one of them reaches every local subscriber whose
        # key matches, ``**`` included, whatever the ACL said of ``**``. The three subjects' at once: one window.
        fresh = {who.cn: client(rig, who) for who in (pki.op1, pki.op2, pki.viewer)}
        try:
            got = _receive_all({cn: (f, f"hild/{RIG}/**") for cn, f in fresh.items()}, rig)
        finally:
            for f in fresh.values():
                f.close()
        for cn, received in got.items():
            seen[cn, "subscribe **"] = received
    finally:
        spy.undeclare()
    allowed = {
        (who, what)
        for who in ("op1", "op2", "viewer1")
        for what in ("query query", "subscribe telemetry", "subscribe status", "subscribe events")
    } | {("op1", "query ctl/op1"), ("op2", "query ctl/op2")}
    assert {k for k, v in seen.items() if v} == allowed, seen
    assert len(seen) == 3 * 14
    assert rig.taken == [] and sink == []  # status queries do not reach the loop; no put got in


def test_the_access_control_grants_each_operator_its_own_key_only() -> None:
    acl = access_control(RIG, OPERATORS)
    assert acl["default_permission"] == "deny" and acl["enabled"] is True
    rules = {r["id"]: r for r in acl["rules"]}
    for cn in OPERATORS:
        policy = next(p for p in acl["policies"] if p["subjects"] == [f"operator {cn}"])
        keys = {k for rid in policy["rules"] for k in rules[rid]["key_exprs"]}
        assert keys == {f"hild/{RIG}/ctl/{cn}/*"}
        assert {m for rid in policy["rules"] for m in rules[rid]["messages"]} == {
            "query",
            "reply",
            "declare_queryable",
        }
    assert rules["no admin space"]["permission"] == "deny" and rules["no admin space"]["key_exprs"] == ["@/**"]
    allowing = [r for r in acl["rules"] if r["permission"] == "allow"]
    assert not any(m in ("put", "delete") and "ingress" in r["flows"] for r in allowing for m in r["messages"])


# ----- remote control off ---------------------------------------------------------------------------------------
def test_remote_control_off_means_no_ctl_queryable_at_all() -> None:
    port = free_port()
    pub = TelemetryPublisher(TelemetryConfig(rig=RIG, listen=(f"tcp/127.0.0.1:{port}",)))
    plane = ControlPlane(Mailbox(), lambda c, d: None, dict, lambda: "READY")
    try:
        assert open_remote_control(RemoteConfig(), RIG, plane, telemetry=pub) is None
        assert with_remote(pub.cfg, RemoteConfig()) == pub.cfg
        peer = zenoh.open(zenoh_config("client", [], [f"tcp/127.0.0.1:{port}"]))
        try:
            got = [r for r in peer.get(f"hild/{RIG}/ctl/**", timeout=NO_REPLY_S) if r.ok is not None]
            got += [r for r in peer.get(ctl_key(RIG, "op1", "start"), timeout=NO_REPLY_S) if r.ok is not None]
        finally:
            peer.close()
        assert got == [] and plane.mailbox.submitted == 0
    finally:
        pub.close()


def test_ctl_queryables_never_go_on_a_session_without_tls_and_access_control(pki: Pki) -> None:
    port = free_port()
    cfg = remote_cfg(pki, port)
    plain = TelemetryPublisher(TelemetryConfig(rig=RIG, listen=(f"tcp/127.0.0.1:{free_port()}",)))
    plane = ControlPlane(Mailbox(), lambda c, d: None, dict, lambda: "READY")
    try:
        with pytest.raises(ConfigError, match=r"the telemetry session was not opened with remote\.listen"):
            open_remote_control(cfg, RIG, plane, telemetry=plain)
    finally:
        plain.close()
    other = remote_cfg(pki, port, operators=("op1",))  # TLS, but another list of operators
    tls = TelemetryPublisher(with_remote(TelemetryConfig(rig=RIG), other))
    try:
        with pytest.raises(ConfigError, match="not opened with"):
            open_remote_control(cfg, RIG, plane, telemetry=tls)
    finally:
        tls.close()


def test_a_session_of_its_own_when_telemetry_is_off(pki: Pki) -> None:
    port = free_port()
    box = Mailbox()

    def loop(stop: threading.Event) -> None:
        while not stop.is_set():
            if (req := box.poll()) is not None:
                req.answer(Reply(True, f"{req.who} {req.text}", "READY"))
            stop.wait(0.001)

    stop = threading.Event()
    t = threading.Thread(target=loop, args=(stop,))
    t.start()
    remote = open_remote_control(
        remote_cfg(pki, port), RIG, ControlPlane(box, lambda c, d: None, dict, lambda: "READY")
    )
    assert remote is not None
    try:
        s = open_client(f"tls/localhost:{port}", str(pki.ca), str(pki.op2.cert), str(pki.op2.key), 2.0)
        try:
            [reply] = ask(s, ctl_key(RIG, "op2", "reset"))
        finally:
            s.close()
        assert reply["accepted"] and reply["reason"] == "cert CN op2 (zenoh) reset"
    finally:
        remote.close()
        stop.set()
        t.join()


# ----- the client's end ---------------------------------------------------------------------------------------------
def test_nobody_answering_is_a_clear_error_within_two_seconds(pki: Pki, capsys: pytest.CaptureFixture[str]) -> None:
    ep = f"tls/localhost:{free_port()}"
    t0 = time.monotonic()
    rc = main(
        [
            "ctl",
            "--zenoh-connect",
            ep,
            "--ca",
            str(pki.ca),
            "--cert",
            str(pki.op1.cert),
            "--key",
            str(pki.op1.key),
            "--timeout",
            "1",
            "status",
        ]
    )
    assert rc == 3 and time.monotonic() - t0 < 2.5
    assert f"no Zenoh session to {ep} within 1 s" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (("--socket", "x.sock"), "--socket and --zenoh-connect: give one"),
        (("--ca", "/nonexistent/ca.pem"), "--ca '/nonexistent/ca.pem': no such file"),
        (("--key", None), "--zenoh-connect needs --key"),
        (("--cn", "*"), "--cn: common name '*' is not"),
    ],
)
def test_bad_client_arguments_are_named(
    pki: Pki, extra: tuple[str, str | None], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    args = [
        "ctl",
        "--zenoh-connect",
        "tls/localhost:1",
        "--ca",
        str(pki.ca),
        "--cert",
        str(pki.op1.cert),
        "--key",
        str(pki.op1.key),
    ]
    opt, value = extra
    if value is None:
        i = args.index(opt)
        del args[i : i + 2]
    elif opt in args:
        args[args.index(opt) + 1] = value
    else:
        args += [opt, value]
    assert main([*args, "status"]) == 2
    assert message in capsys.readouterr().err


def test_the_client_reads_its_cn_from_its_certificate(pki: Pki, tmp_path: Path) -> None:
    assert common_name(pki.viewer.cert) == "viewer1"
    (tmp_path / "junk.pem").write_text("-----BEGIN CERTIFICATE-----\nnope\n-----END CERTIFICATE-----\n")
    with pytest.raises(ConfigError, match="not a PEM certificate"):
        common_name(tmp_path / "junk.pem")
    bad = pki.lab.issue("a/b*", "slashed")
    with pytest.raises(ConfigError, match="common name 'a/b\\*' is not"):
        common_name(bad.cert)
    c = client_zenoh_config("tls/localhost:7447", "ca.pem", "op.pem", "op.key", 1.5)
    tls = json.loads(c.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["connect_certificate"] == str(Path("op.pem").absolute())
    assert json.loads(c.get_json("connect/timeout_ms")) == 1500
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False


# ----- common names are safe key chunks ---------------------------------------------------------------------------
_CN_RE = re.compile(r"[A-Za-z0-9_.-][A-Za-z0-9_.@-]{0,63}")


@given(st.text(alphabet=st.sampled_from("abZ09_.-@/*$?#! é"), max_size=70))
def test_an_accepted_cn_is_one_literal_chunk_the_queryable_matches(cn: str) -> None:
    try:
        check_common_name(cn)
    except ConfigError as err:
        assert repr(cn[:80]) in str(err) and not _CN_RE.fullmatch(cn)
        return
    assert _CN_RE.fullmatch(cn)
    own = zenoh.KeyExpr(ctl_key(RIG, cn, "start"))
    assert zenoh.KeyExpr(f"hild/{RIG}/ctl/{cn}/*").includes(own)  # the daemon's queryable sees it
    assert not own.includes(zenoh.KeyExpr(ctl_key(RIG, "op1" if cn != "op1" else "op2", "start")))
    assert not zenoh.KeyExpr(f"hild/{RIG}/ctl/{cn}/*").includes(zenoh.KeyExpr(ctl_key(RIG, cn + "x", "start")))


# ----- config checks at start -------------------------------------------------------------------------------------
def _raw(pki: Pki, **remote: Any) -> dict[str, Any]:
    table: dict[str, Any] = {
        "enabled": True,
        "listen": ["tls/127.0.0.1:7448"],
        "tls_ca": str(pki.ca),
        "tls_cert": str(pki.rig.cert),
        "tls_key": str(pki.rig.key),
        "operators": ["op1"],
    }
    table.update(remote)
    return {"remote": {k: v for k, v in table.items() if v is not None}}


def test_a_good_remote_config_makes_the_telemetry_session_the_tls_endpoint(pki: Pki) -> None:
    cfg = config_from_dict(_raw(pki))
    assert cfg.remote.enabled and cfg.remote.operators == ("op1",)
    assert cfg.telemetry.listen == ("tls/127.0.0.1:7448",) and cfg.telemetry.mode == "peer"
    acl = json.loads(cfg.telemetry.extra["access_control"])
    assert acl == access_control("rig", ("op1",))
    tls = json.loads(cfg.telemetry.extra["transport/link/tls"])
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] == str(pki.ca)
    off = config_from_dict({})
    assert not off.remote.enabled and off.telemetry.listen == ("tcp/127.0.0.1:7447",) and not off.telemetry.extra


def _key_file(tmp_path: Path, pki: Pki, mode: int) -> str:
    p = tmp_path / f"rig-{mode:o}.key"
    p.write_bytes(pki.rig.key.read_bytes())
    os.chmod(p, mode)
    return str(p)


def _encrypted_key(tmp_path: Path, pki: Pki) -> str:
    from cryptography.hazmat.primitives import serialization

    key = serialization.load_pem_private_key(pki.rig.key.read_bytes(), password=None)
    p = tmp_path / "rig-encrypted.key"
    pem = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.BestAvailableEncryption(b"secret"),
    )
    p.write_bytes(pem)
    os.chmod(p, 0o600)
    return str(p)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"listen": []}, "remote.listen: remote control needs at least one tls/HOST:PORT endpoint, got none"),
        ({"listen": ["tcp/127.0.0.1:7447"]}, "remote.listen: endpoint 'tcp/127.0.0.1:7447' is not tls/HOST:PORT"),
        ({"listen": ["tls/nowhere"]}, "remote.listen: endpoint 'tls/nowhere' is not of the form proto/host:port"),
        ({"tls_ca": None}, "remote.tls_ca: remote control needs it (a PEM file), got none"),
        ({"tls_cert": None}, "remote.tls_cert: remote control needs it (a PEM file), got none"),
        ({"tls_key": None}, "remote.tls_key: remote control needs it (a PEM file), got none"),
        ({"tls_ca": "/nonexistent/ca.pem"}, "remote.tls_ca = '/nonexistent/ca.pem': cannot be read: No such file"),
        ({"operators": []}, "remote.operators: remote control needs at least one operator's common name, got none"),
        ({"operators": ["op1", "*"]}, "remote.operators: common name '*' is not"),
        ({"operators": ["@admin"]}, "remote.operators: common name '@admin' is not"),
        ({"operators": ["op1", "op1"]}, "remote.operators: 'op1' listed more than once"),
        ({"operators": "op1"}, "remote.operators"),
        ({"remote": True}, "remote.remote"),
    ],
)
def test_a_remote_config_without_tls_ca_or_operators_is_refused_naming_the_key(
    pki: Pki, change: dict[str, Any], message: str
) -> None:
    with pytest.raises(ConfigError) as exc:
        config_from_dict(_raw(pki, **change))
    assert message in str(exc.value)


def test_files_that_do_not_parse_or_do_not_belong_together_are_refused(pki: Pki, tmp_path: Path) -> None:
    junk = tmp_path / "junk.pem"
    junk.write_text("hello\n")
    cases = [
        ({"tls_ca": str(junk)}, f"remote.tls_ca = {str(junk)!r}: not a PEM certificate"),
        ({"tls_ca": str(pki.op1.cert)}, "CN=op1 is not a CA (no CA:TRUE)"),
        ({"tls_cert": str(junk)}, f"remote.tls_cert = {str(junk)!r}: not a PEM certificate"),
        ({"tls_key": _key_file(tmp_path, pki, 0o640)}, None),  # group-readable (group hild) is fine
        ({"tls_key": str(junk)}, f"remote.tls_key = {str(junk)!r}: not a PEM private key"),
        ({"tls_key": str(pki.op1.key)}, "is not the key of remote.tls_cert"),
        ({"tls_cert": str(pki.forged.cert), "tls_key": str(pki.forged.key)}, "is not issued by the CA of"),
        ({"tls_key": _key_file(tmp_path, pki, 0o644)}, "readable by every user (mode 0644): chmod 600 or 640"),
        ({"tls_key": _encrypted_key(tmp_path, pki)}, "encrypted (the daemon reads it unattended)"),
    ]
    for change, message in cases:
        if message is None:
            assert config_from_dict(_raw(pki, **change)).remote.enabled
            continue
        with pytest.raises(ConfigError) as exc:
            config_from_dict(_raw(pki, **change))
        assert message in str(exc.value), (change, str(exc.value))


@pytest.mark.parametrize("name", ["tls_ca", "tls_cert", "tls_key"])
def test_a_tls_file_every_user_may_write_is_refused(pki: Pki, tmp_path: Path, name: str) -> None:
    """Who may command the rig is whoever holds a certificate of ``tls_ca``: a CA file any local user may write
    lets anyone add a CA of their own and issue themselves an operator's certificate."""
    src = {"tls_ca": pki.ca, "tls_cert": pki.rig.cert, "tls_key": pki.rig.key}[name]
    p = tmp_path / f"writable-{name}.pem"
    p.write_bytes(src.read_bytes())
    os.chmod(p, 0o602 if name == "tls_key" else 0o646)
    with pytest.raises(ConfigError) as exc:
        config_from_dict(_raw(pki, **{name: str(p)}))
    assert f"remote.{name} = {str(p)!r}: writable by every user (mode 0" in str(exc.value)


def test_an_expired_rig_certificate_is_refused(pki: Pki) -> None:
    old = pki.lab.issue("localhost", "old-rig", valid_from=dt.datetime.now(dt.UTC) - dt.timedelta(days=3), days=1)
    with pytest.raises(ConfigError, match=r"valid only from .* UTC, not now"):
        config_from_dict(_raw(pki, tls_cert=str(old.cert), tls_key=str(old.key)))


def test_remote_control_needs_the_rig_to_be_the_listening_peer(pki: Pki) -> None:
    raw = _raw(pki) | {"telemetry": {"mode": "client", "listen": [], "connect": ["tcp/127.0.0.1:7447"]}}
    with pytest.raises(ConfigError, match=r"telemetry\.mode = 'client': with remote\.enabled = true"):
        config_from_dict(raw)
    raw = _raw(pki) | {"telemetry": {"connect": ["tcp/127.0.0.1:7447"]}}
    with pytest.raises(ConfigError, match="connects only over tls/"):
        config_from_dict(raw)


def test_check_config_exits_2_naming_the_key(pki: Pki, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "remote.toml"
    p.write_text(f'[remote]\nenabled = true\nlisten = ["tls/127.0.0.1:7448"]\ntls_ca = "{pki.ca}"\n')
    assert main(["check-config", str(p)]) == 2
    err = capsys.readouterr().err
    assert "remote.tls_cert: remote control needs it" in err and "remote.operators: remote control needs" in err


def test_relative_tls_paths_are_read_from_the_config_folder(
    pki: Pki, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """As systemd runs the daemon, in ``/``: ``tls_ca = "tls/ca.pem"`` is the file beside the config."""
    import shutil

    from hild.daemon.config import load_config

    tls = tmp_path / "etc-hild" / "tls"
    tls.mkdir(parents=True)
    for src, name in ((pki.ca, "ca.pem"), (pki.rig.cert, "rig.pem"), (pki.rig.key, "rig.key")):
        shutil.copy(src, tls / name)  # the key keeps its mode
    cfg_path = tls.parent / "rig.toml"
    cfg_path.write_text(
        '[remote]\nenabled = true\nlisten = ["tls/127.0.0.1:7448"]\noperators = ["op1"]\n'
        'tls_ca = "tls/ca.pem"\ntls_cert = "tls/rig.pem"\ntls_key = "tls/rig.key"\n'
    )
    monkeypatch.chdir("/")
    remote = load_config(cfg_path).remote
    assert (remote.tls_ca, remote.tls_cert, remote.tls_key) == tuple(
        str(tls / n) for n in ("ca.pem", "rig.pem", "rig.key")
    )


def test_an_operator_in_peer_mode_is_routed_to_its_own_queryable_only(pki: Pki, rig: Rig) -> None:
    """The rig declares each operator's queryable to that operator alone: a peer (not only a client) finds it."""
    c = client_zenoh_config(rig.endpoint, str(pki.ca), str(pki.op2.cert), str(pki.op2.key), 2.0)
    c.insert_json5("mode", '"peer"')
    s = zenoh.open(c)
    try:
        assert _wait(lambda: bool(ask(s, ctl_key(RIG, "op2", "status"), timeout_s=0.5)))
        assert ask(s, ctl_key(RIG, "op1", "status"), timeout_s=NO_REPLY_S) == []
    finally:
        s.close()
    assert rig.taken == []


def test_a_viewer_watches_the_events_with_hild_ctl(pki: Pki, rig: Rig) -> None:
    import subprocess
    import sys

    args = ctl(pki, pki.viewer, rig, "watch")
    proc = subprocess.Popen(
        [sys.executable, "-m", "hild", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None
        os.set_blocking(proc.stdout.fileno(), False)
        lines: list[str] = []

        def got_one() -> bool:
            rig.pub.event("probe", "seen by a viewer")
            lines.extend(ln for ln in (proc.stdout.readline(),) if ln)  # type: ignore[union-attr]
            return bool(lines)

        assert _wait(got_one, 15.0), proc.stderr.read() if proc.poll() is not None else "no event"  # type: ignore[union-attr]
        ev = json.loads(lines[0])
        assert ev["rig"] == RIG and ev["kind"] == "probe" and ev["reason"] == "seen by a viewer"
    finally:
        proc.terminate()
        proc.wait(10)
        for f in (proc.stdout, proc.stderr):
            if f is not None:
                f.close()


def test_a_remote_abort_is_not_held_up_behind_another_operators_program_check() -> None:
    """The socket answers abort and status on a worker of their own, so that no program check delays them; the
    remote queries must too. Behind one worker, an abort waited for the check of another operator's load, and
    past its own deadline was withdrawn, never carried out. Queries handed over as Zenoh's callback hands them,
    on a fake session (no network)."""
    from hild.daemon.remote import RemoteControl

    release, checking = threading.Event(), threading.Event()

    def validate(cmd: Command, doc: dict[str, Any]) -> Any:
        if cmd is Command.LOAD:
            checking.set()
            assert release.wait(10.0)
        return None

    box = Mailbox()
    plane = ControlPlane(box, validate, dict, lambda: "READY")
    session = FakeSession()
    rc = RemoteControl(session, RIG, OPERATORS, plane)
    try:
        load = FakeQuery(f"hild/{RIG}/ctl/op2/load", b'{"command": "load", "program": "slow", "timeout_s": 30}')
        session.callbacks[f"hild/{RIG}/ctl/op2/*"](load)
        assert checking.wait(20.0)  # op2's load is in its check
        abort = FakeQuery(f"hild/{RIG}/ctl/op1/abort")
        session.callbacks[f"hild/{RIG}/ctl/op1/*"](abort)
        req = None
        t_end = time.monotonic() + 20.0
        while req is None and time.monotonic() < t_end:  # the loop's side: the abort reaches the mailbox
            req = box.poll()
            time.sleep(0.001)
        assert req is not None and req.command is Command.ABORT, "the abort waited behind the check"
        req.answer(Reply(True, "aborted", "FAULT"))
        assert abort.done.wait(20.0) and abort.replies[0]["accepted"] and not load.done.is_set()
    finally:
        release.set()
        # the loop's side once more: op2's load, its check released, reaches the mailbox and is answered, and
        # close finds its worker done (left unanswered, close gives up on that worker after its 2 s)
        t_end = time.monotonic() + 5.0
        while not load.done.is_set() and time.monotonic() < t_end:
            if (late := box.poll()) is not None:
                late.answer(Reply(False, "the test is over", "FAULT"))
            time.sleep(0.001)
        rc.close()


def test_remote_status_queries_do_not_lock_out_a_remote_abort() -> None:
    """As on the socket: status queries waiting for the reserved worker leave room for an abort (here the worker
    is held in a status, and sixteen more wait behind it)."""
    from hild.daemon.remote import QUEUE, RemoteControl

    release, answering = threading.Event(), threading.Event()

    def status() -> dict[str, Any]:
        answering.set()
        assert release.wait(10.0)
        return {}

    plane = ControlPlane(Mailbox(), lambda c, d: None, status, lambda: "RUNNING")
    session = FakeSession()
    rc = RemoteControl(session, RIG, OPERATORS, plane)
    ask = session.callbacks[f"hild/{RIG}/ctl/op1/*"]
    try:
        ask(FakeQuery(f"hild/{RIG}/ctl/op1/status"))
        assert answering.wait(10.0)  # the reserved worker is in that one
        polls = [FakeQuery(f"hild/{RIG}/ctl/op1/status") for _ in range(QUEUE)]
        for q in polls:
            ask(q)
        abort = FakeQuery(f"hild/{RIG}/ctl/op1/abort")
        ask(abort)
        assert abort.replies == [], abort.replies  # not refused at once: it waits its turn
        assert any(q.replies and q.replies[0]["reason"].startswith("busy") for q in polls)
    finally:
        release.set()
        rc.close()
