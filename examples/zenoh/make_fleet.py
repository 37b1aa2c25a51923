#!/usr/bin/env python3
"""Write a fleet's Zenoh configurations: one file per process, ``sysid-SYSID.json5``.

Hand them to a run with ``sitl-formation run --zenoh-config 'DIR/sysid-{sysid}.json5'``
(every process replaces ``{sysid}`` with its own sysid: vehicles 1..N, the ground 255).
See docs/zenoh-security.md for what each layout guarantees and why.

    python examples/zenoh/make_fleet.py usrpwd-hub --out DIR [--sysids 1,2,3]
    python examples/zenoh/make_fleet.py mtls-mesh  --out DIR [--sysids 1,2,3] [--tls-port 7448]
    python examples/zenoh/make_fleet.py certs      --out DIR [--sysids 1,2,3]

usrpwd-hub  user/password authentication (transport/auth/usrpwd). The ground is a
            Zenoh *router* and the only process that checks credentials and holds the
            access control; vehicles are clients that connect to it and listen nowhere.
            Writes sysid-*.json5 and credentials.txt (random passwords; --demo: the
            fixed, public demo passwords of the committed example).
mtls-mesh   mutual TLS (transport/link/tls, enable_mtls): every process has its own
            certificate (CN = its name) from one fleet CA; all processes are peers and
            every one holds the same access control. Writes sysid-*.json5 and, unless
            --no-certs, certs/ (needs the ``cryptography`` package).
certs       only the CA and the per-process certificates of mtls-mesh, into DIR.

Paths inside the files are written as DIR is given: a relative --out gives paths
relative to the directory the fleet is started from (zenoh resolves them against
the process's working directory, not the file's).

The access control (both layouts): default deny; every fleet member may subscribe
to ``sitlf/**`` and be handed any ``sitlf/**`` sample; a member may *put* only on
the keys of its own sysid and only on the planes its role publishes: a vehicle N on
v2v/N, tlm/N, sim/ready/N, sim/done/N; the ground on sim/tick/255, sim/status/255,
cmd/255; the CLI on sim/ctl/254; the monitor nothing. Deletes, queries and liveliness
are denied to everyone.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import secrets
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

GROUND, CLI, MONITOR = 255, 254, 253
ROLE_NAMES = {GROUND: "ground", CLI: "cli", MONITOR: "monitor"}
VEHICLE_PLANES = ("v2v", "tlm", "sim/ready", "sim/done")
ROLE_PLANES = {GROUND: ("sim/tick", "sim/status", "cmd"), CLI: ("sim/ctl",), MONITOR: ()}
DEFAULT_SYSIDS = (1, 2, 3)  # the paper scenario
DEFAULT_TLS_PORT = 7448


def name_of(sysid: int) -> str:
    """The user name / certificate common name of a process: ``uav{N}`` for a vehicle, else its role."""
    return ROLE_NAMES.get(sysid, f"uav{sysid}")


def members(vehicles: Sequence[int]) -> list[int]:
    return [*vehicles, GROUND, CLI, MONITOR]


def acl(vehicles: Sequence[int], subject_field: str) -> dict[str, Any]:
    """The ``access_control`` section; ``subject_field`` is ``usernames`` or ``cert_common_names``."""
    everyone = [name_of(s) for s in members(vehicles)]
    rules: list[dict[str, Any]] = [
        {
            "id": "subscribe",
            "permission": "allow",
            "flows": ["ingress", "egress"],
            "messages": ["declare_subscriber"],
            "key_exprs": ["sitlf/**"],
        },
        {"id": "deliver", "permission": "allow", "flows": ["egress"], "messages": ["put"], "key_exprs": ["sitlf/**"]},
    ]
    subjects: list[dict[str, Any]] = [{"id": "fleet", subject_field: everyone}]
    policies: list[dict[str, Any]] = [{"rules": ["subscribe", "deliver"], "subjects": ["fleet"]}]
    for s in members(vehicles):
        planes = ROLE_PLANES.get(s, VEHICLE_PLANES)
        if not planes:
            continue
        name = name_of(s)
        rules.append(
            {
                "id": f"put-as-{s}",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["put"],
                "key_exprs": [f"sitlf/*/{p}/{s}" for p in planes],
            }
        )
        subjects.append({"id": name, subject_field: [name]})
        policies.append({"rules": [f"put-as-{s}"], "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def _dump(path: Path, header: str, body: dict[str, Any], *, private: bool = False) -> None:
    text = "".join(f"// {line}\n".replace("// \n", "//\n") for line in header.strip().splitlines())
    text += _json5(body) + "\n"
    _write(path, text, private=private)


def _json5(v: Any, indent: str = "") -> str:
    """JSON (so valid JSON5) laid out for reading: a small object or a list of scalars on one line."""
    inner = indent + "  "
    flat = json.dumps(v, separators=(", ", ": "))
    if (
        not isinstance(v, (dict, list))
        or len(indent) + len(flat) <= 110
        and (isinstance(v, list) or all(not isinstance(x, dict) for x in v.values()))
    ):
        return flat
    if isinstance(v, dict):
        items = [f"{inner}{json.dumps(k)}: {_json5(x, inner)}" for k, x in v.items()]
        return "{\n" + ",\n".join(items) + "\n" + indent + "}"
    return "[\n" + ",\n".join(inner + _json5(x, inner) for x in v) + "\n" + indent + "]"


def _write(path: Path, text: str | bytes, *, private: bool = False) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    data = text.encode() if isinstance(text, str) else text
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600 if private else 0o644)


def usrpwd_hub(out: Path, vehicles: Sequence[int], *, demo: bool = False) -> None:
    passwords = {s: (f"demo-{name_of(s)}-not-secret" if demo else secrets.token_urlsafe(18)) for s in members(vehicles)}
    _write(out / "credentials.txt", "".join(f"{name_of(s)}:{pw}\n" for s, pw in passwords.items()), private=True)
    _dump(
        out / f"sysid-{GROUND}.json5",
        f"""
Ground (sysid {GROUND}) of the usrpwd-hub layout: a Zenoh router. Every other process
connects to it (the launcher's --listen endpoint) with a user name and password, and it
checks them against credentials.txt. It is the only process that holds the access
control, and the only one that can: user/password authenticates the side that opens a
link to the side that accepts it, never the other way round, so only an acceptor of every
link knows who is on each link. Generated by examples/zenoh/make_fleet.py.
""",
        {
            "mode": "router",
            "transport": {"auth": {"usrpwd": {"dictionary_file": str(out / "credentials.txt")}}},
            "access_control": acl(vehicles, "usernames"),
        },
    )
    for s in members(vehicles):
        if s == GROUND:
            continue
        _dump(
            out / f"sysid-{s}.json5",
            f"""
{name_of(s)} (sysid {s}) of the usrpwd-hub layout: a Zenoh client of the ground's router,
listening nowhere, so every sample it sends or gets passes the router's access control.
Holds its own password only. Generated by examples/zenoh/make_fleet.py.
""",
            {
                "mode": "client",
                "listen": {"endpoints": []},
                "transport": {"auth": {"usrpwd": {"user": name_of(s), "password": passwords[s]}}},
            },
            private=True,
        )


def mtls_mesh(out: Path, vehicles: Sequence[int], *, tls_port: int = DEFAULT_TLS_PORT, certs: bool = True) -> None:
    certdir = out / "certs"
    rendezvous = f"tls/127.0.0.1:{tls_port}"
    control = acl(vehicles, "cert_common_names")
    for s in members(vehicles):
        name = name_of(s)
        tls = {
            "root_ca_certificate": str(certdir / "ca.pem"),
            "enable_mtls": True,
            "listen_certificate": str(certdir / f"{name}.pem"),
            "listen_private_key": str(certdir / f"{name}.key"),
            "connect_certificate": str(certdir / f"{name}.pem"),
            "connect_private_key": str(certdir / f"{name}.key"),
        }
        body: dict[str, Any] = {}
        if s == GROUND:
            body["listen"] = {"endpoints": [rendezvous]}
            role = (
                f"the rendezvous.\nIt listens on {rendezvous} (the launcher's tcp --listen is overridden); "
                "the others connect\nto it and then to each other directly (gossip)"
            )
        else:
            body["listen"] = {"endpoints": ["tls/127.0.0.1:0"]}
            body["connect"] = {"endpoints": [rendezvous]}
            role = (
                f"a peer.\nIt connects to the ground at {rendezvous} (the launcher's tcp --connect is "
                "overridden)\nand then to every other peer directly (gossip)"
            )
        body["transport"] = {"link": {"protocols": ["tls"], "tls": tls}}
        body["access_control"] = control
        _dump(
            out / f"sysid-{s}.json5",
            f"""
{name} (sysid {s}) of the mtls-mesh layout: {role}.
Mutual TLS: each side of every link proves its certificate's common name, so each
process filters what it receives by who sent it (the same access control in every file).
Generated by examples/zenoh/make_fleet.py; certificates: make_fleet.py certs.
""",
            body,
        )
    if certs:
        make_certs(certdir, [name_of(s) for s in members(vehicles)])


def make_certs(out: Path, names: Sequence[str], *, days: int = 30, addresses: Sequence[str] = ()) -> None:
    """A fleet CA (``ca.pem``; its key is not kept) and ``NAME.pem``/``NAME.key`` for each name, CN = NAME.

    Each certificate serves both ways (server and client auth) for 127.0.0.1 and
    localhost, and for each IP address of ``addresses`` (a router's on a network of
    several hosts: a client checks the address it connects to against these); the
    keys are EC P-256 in PKCS#8, written 0600.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    alt_names: list[x509.GeneralName] = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    alt_names += [x509.IPAddress(ipaddress.ip_address(a)) for a in addresses if a != "127.0.0.1"]
    now = datetime.datetime.now(datetime.UTC)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "sitl-formation fleet CA")])
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    _write(out / "ca.pem", ca.public_bytes(serialization.Encoding.PEM))
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca_name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(
                x509.SubjectAlternativeName(alt_names),
                critical=False,
            )
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        _write(out / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM))
        _write(
            out / f"{name}.key",
            key.private_bytes(
                serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
            ),
            private=True,
        )


def _sysids(text: str) -> list[int]:
    out = sorted({int(x) for x in text.split(",") if x.strip()})
    if not out or any(not 1 <= s <= 250 for s in out):
        raise argparse.ArgumentTypeError("vehicle sysids are integers in [1, 250], comma separated")
    return out


def _address(text: str) -> str:
    try:
        return str(ipaddress.ip_address(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"an IP address (e.g. 10.0.0.1), got {text!r}") from None


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("layout", choices=("usrpwd-hub", "mtls-mesh", "certs"))
    p.add_argument("--out", type=Path, required=True, help="directory to write")
    p.add_argument("--sysids", type=_sysids, default=list(DEFAULT_SYSIDS), help="vehicle sysids (default 1,2,3)")
    p.add_argument("--demo", action="store_true", help="usrpwd-hub: the fixed demo passwords (public: tests only)")
    p.add_argument("--tls-port", type=int, default=DEFAULT_TLS_PORT, help="mtls-mesh: the ground's TLS port")
    p.add_argument("--no-certs", action="store_true", help="mtls-mesh: do not write certs/")
    p.add_argument("--name", action="append", default=[], help="certs: one more certificate (e.g. router); repeatable")
    p.add_argument(
        "--address",
        action="append",
        default=[],
        type=_address,
        help="certs: an IP address every certificate also serves (a router's on a network of hosts); repeatable",
    )
    a = p.parse_args(argv)
    if a.layout == "usrpwd-hub":
        usrpwd_hub(a.out, a.sysids, demo=a.demo)
    elif a.layout == "mtls-mesh":
        mtls_mesh(a.out, a.sysids, tls_port=a.tls_port, certs=not a.no_certs)
    else:
        make_certs(a.out, [*(name_of(s) for s in members(a.sysids)), *a.name], addresses=a.address)
    print(f"written: {a.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
