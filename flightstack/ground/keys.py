"""Swarm credentials: a certificate authority, one certificate per drone and one for the ground station (mutual
TLS for Zenoh), the Zenoh access-control rules that bind each certificate to the keys it may publish, and a
MAVLink 2 signing key per vehicle. `flightstack keys init|add|revoke|show` (docs/security.md) makes them.

A swarm folder (`init_swarm`):

    swarm.json              the manifest: swarm name, drones, revoked drones, the CA's SHA-256 fingerprint
    ca/ca.pem  ca/ca.key    the authority; its key stays with the operator (it signs new drones), never on
                            a drone
    access.json             the Zenoh access-control block every node loads (`access_control`)
    ground/                 what the ground station needs: ca.pem, cert.pem, key.pem, access.json
    drone_<k>/              what goes onto drone k, and nothing of another drone: ca.pem, cert.pem, key.pem,
                            access.json, mavlink.key

Private keys (`*.key`, `key.pem`) are written 0600 and their folders 0700; certificates and the access rules
are public. Certificates are ECDSA P-256, valid `VALID_DAYS`; the common name says who holds it
(`drone-<k>.<swarm>`, `ground.<swarm>`), which is what the access rules match.

The access rules (`access_rules`), deny by default: from any member, subscriptions and liveliness queries
on the swarm's keys (reading); from drone k, puts only on its own state, progress and readiness keys and its
own liveliness tokens (mesh and control session), and queries on the time key (the clock exchange); from the
ground station, puts on the launch, go, stop and emergency-stop keys, and the time queryable and its
replies, so that no other node can answer a drone's clock exchange (`flightstack.timesync`). Every node may
send anything on the swarm's keys (egress): what a receiver accepts is decided by its own ingress rules.

Revoking a drone (`revoke_drone`) removes its subject from the access rules and lists it as revoked; every
node must get the new access.json (and restart its session, as Zenoh reads the rules once) for it to take
effect, because Zenoh checks no revocation list during the handshake.

The cryptography package is needed here only (the ground side); a drone only reads the files.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import secrets
from pathlib import Path
from typing import Any

from ..peer import KEY_PREFIX, MAX_DRONE_ID, _swarm_chunk

MANIFEST_SCHEMA = "flightstack.keys.v1"
VALID_DAYS = 365
MAVLINK_KEY_BYTES = 32
ACL_MESSAGES_READ = ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query")
ACL_MESSAGES_ALL = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)


class KeysError(ValueError):
    """A swarm folder that cannot be made or changed as asked; the message says why."""


def drone_name(swarm: str, drone_id: int) -> str:
    return f"drone-{drone_id}.{swarm}"


def ground_name(swarm: str) -> str:
    return f"ground.{swarm}"


def read_manifest(folder: str | Path) -> dict[str, Any]:
    path = Path(folder) / "swarm.json"
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise KeysError(
            f"{folder}: no swarm.json, not a swarm folder (make one with `flightstack keys init`)"
        ) from None
    except json.JSONDecodeError as exc:
        raise KeysError(f"{path}: not JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("schema") != MANIFEST_SCHEMA:
        raise KeysError(f"{path}: not a {MANIFEST_SCHEMA} manifest")
    return manifest


def access_rules(swarm: str, drones: list[int]) -> dict[str, Any]:
    """The Zenoh `access_control` block of the module docstring for these drones."""
    prefix = f"{KEY_PREFIX}/{swarm}"
    rules: list[dict[str, Any]] = [
        {"id": "send", "permission": "allow", "flows": ["egress"], "messages": list(ACL_MESSAGES_ALL),
         "key_exprs": [f"{prefix}/**"]},
        {"id": "read", "permission": "allow", "flows": ["ingress"], "messages": list(ACL_MESSAGES_READ),
         "key_exprs": [f"{prefix}/**"]},
        {"id": "ground", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
         "key_exprs": [f"{prefix}/launch", f"{prefix}/go", f"{prefix}/stop", f"{prefix}/estop"]},
        # The timebase (flightstack.timesync): only the ground station answers the clock exchange.
        {"id": "ground-time", "permission": "allow", "flows": ["ingress"], "messages": ["declare_queryable", "reply"],
         "key_exprs": [f"{prefix}/time"]},
        {"id": "ask-time", "permission": "allow", "flows": ["ingress"], "messages": ["query"],
         "key_exprs": [f"{prefix}/time"]},
    ]  # fmt: skip
    subjects = [{"id": "ground", "cert_common_names": [ground_name(swarm)]}]
    policies = [{"id": "ground", "rules": ["send", "read", "ground", "ground-time"], "subjects": ["ground"]}]
    for k in drones:
        own = [f"{prefix}/state/{k}", f"{prefix}/progress/{k}", f"{prefix}/ready/{k}"]
        rules.append({"id": f"drone-{k}", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
                      "key_exprs": own})  # fmt: skip
        rules.append({"id": f"drone-{k}-alive", "permission": "allow", "flows": ["ingress"],
                      "messages": ["liveliness_token"],
                      "key_exprs": [f"{prefix}/alive/{k}", f"{prefix}/present/{k}"]})  # fmt: skip
        subjects.append({"id": f"drone-{k}", "cert_common_names": [drone_name(swarm, k)]})
        policies.append({"id": f"drone-{k}", "rules": ["send", "read", "ask-time", f"drone-{k}", f"drone-{k}-alive"],
                         "subjects": [f"drone-{k}"]})  # fmt: skip
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def init_swarm(folder: str | Path, swarm: str, drones: int) -> dict[str, Any]:
    """A new swarm folder (module docstring) for drones 0 .. drones - 1; KeysError if `folder` holds one."""
    folder = Path(folder)
    swarm = _swarm_chunk(swarm)
    if not 1 <= drones <= 254:
        raise KeysError(f"--drones must be in [1, 254], got {drones}")
    if (folder / "swarm.json").exists():
        raise KeysError(f"{folder} already holds a swarm's keys; use `flightstack keys add` to extend it")
    if folder.exists() and any(folder.iterdir()):
        raise KeysError(f"{folder} is not empty: the keys go into a folder of their own")
    x509, serialization, ec, hashes = _crypto()
    _private_dir(folder)
    _private_dir(folder / "ca")
    ca_key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(x509.oid.NameOID.COMMON_NAME, f"ca.{swarm}")])
    now = datetime.datetime.now(datetime.UTC)
    ca_cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True
        )  # key_cert_sign, crl_sign
        .sign(ca_key, hashes.SHA256())
    )
    ca_pem = ca_cert.public_bytes(serialization.Encoding.PEM)
    _write(folder / "ca" / "ca.pem", ca_pem, 0o644)
    _write(folder / "ca" / "ca.key", _key_pem(ca_key, serialization), 0o600)
    manifest: dict[str, Any] = {
        "schema": MANIFEST_SCHEMA,
        "swarm": swarm,
        "drones": list(range(drones)),
        "revoked": [],
        "ca_sha256": hashlib.sha256(ca_cert.public_bytes(serialization.Encoding.DER)).hexdigest(),
        "created": now.isoformat(timespec="seconds"),
    }
    _issue(folder, swarm, None, ca_cert, ca_key)
    for k in range(drones):
        _issue(folder, swarm, k, ca_cert, ca_key)
    _save(folder, manifest)
    return manifest


def add_drone(folder: str | Path, drone_id: int) -> dict[str, Any]:
    """Credentials for one more drone, signed by the swarm's CA; the access rules grow by its subject."""
    folder = Path(folder)
    manifest = read_manifest(folder)
    if not 0 <= drone_id <= MAX_DRONE_ID:
        raise KeysError(f"drone id must be in [0, {MAX_DRONE_ID}], got {drone_id}")
    if drone_id in manifest["drones"]:
        raise KeysError(f"drone {drone_id} already has credentials in {folder}")
    if drone_id in manifest["revoked"]:
        raise KeysError(f"drone {drone_id} was revoked; give the replacement drone another id")
    x509, serialization, _, _ = _crypto()
    try:
        ca_cert = x509.load_pem_x509_certificate((folder / "ca" / "ca.pem").read_bytes())
        ca_key = serialization.load_pem_private_key((folder / "ca" / "ca.key").read_bytes(), password=None)
    except (OSError, ValueError) as exc:
        raise KeysError(f"{folder / 'ca'}: the CA cannot be read ({exc}); a new drone needs its key") from None
    _issue(folder, manifest["swarm"], drone_id, ca_cert, ca_key)
    manifest["drones"] = sorted([*manifest["drones"], drone_id])
    _save(folder, manifest)
    return manifest


def revoke_drone(folder: str | Path, drone_id: int) -> dict[str, Any]:
    """Drop a drone from the access rules and list it as revoked (module docstring: redistribute access.json)."""
    folder = Path(folder)
    manifest = read_manifest(folder)
    if drone_id not in manifest["drones"]:
        raise KeysError(f"drone {drone_id} has no credentials in {folder} (drones: {manifest['drones']})")
    manifest["drones"] = [k for k in manifest["drones"] if k != drone_id]
    manifest["revoked"] = sorted([*manifest["revoked"], drone_id])
    _save(folder, manifest)
    return manifest


# -- helpers ----------------------------------------------------------------------------------------------
def _crypto():
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
    except ImportError:
        raise KeysError("making keys needs the cryptography package: pip install '.[ground]'") from None
    return x509, serialization, ec, hashes


def _issue(folder: Path, swarm: str, drone_id: int | None, ca_cert, ca_key) -> None:
    """One node's folder: its key and certificate (signed by the CA), the CA certificate, the MAVLink key."""
    x509, serialization, ec, hashes = _crypto()
    target = folder / ("ground" if drone_id is None else f"drone_{drone_id}")
    _private_dir(target)
    key = ec.generate_private_key(ec.SECP256R1())
    common = ground_name(swarm) if drone_id is None else drone_name(swarm, drone_id)
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(x509.oid.NameOID.COMMON_NAME, common)]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.SubjectAlternativeName([x509.DNSName(common)]), critical=False)
        .add_extension(
            x509.ExtendedKeyUsage([x509.oid.ExtendedKeyUsageOID.SERVER_AUTH, x509.oid.ExtendedKeyUsageOID.CLIENT_AUTH]),
            critical=False,
        )
        .sign(ca_key, hashes.SHA256())
    )
    _write(target / "ca.pem", ca_cert.public_bytes(serialization.Encoding.PEM), 0o644)
    _write(target / "cert.pem", cert.public_bytes(serialization.Encoding.PEM), 0o644)
    _write(target / "key.pem", _key_pem(key, serialization), 0o600)
    if drone_id is not None:
        _write(target / "mavlink.key", (secrets.token_bytes(MAVLINK_KEY_BYTES).hex() + "\n").encode(), 0o600)


def _save(folder: Path, manifest: dict[str, Any]) -> None:
    """The manifest and the access rules, at the top and in every member's folder."""
    rules = json.dumps(access_rules(manifest["swarm"], manifest["drones"]), indent=2).encode()
    _write(folder / "access.json", rules, 0o644)
    for k in manifest["drones"]:
        _write(folder / f"drone_{k}" / "access.json", rules, 0o644)
    _write(folder / "ground" / "access.json", rules, 0o644)
    _write(folder / "swarm.json", json.dumps(manifest, indent=2).encode(), 0o644)


def _key_pem(key, serialization) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _private_dir(path: Path) -> None:
    path.mkdir(parents=True, exist_ok=True)
    os.chmod(path, 0o700)


def _write(path: Path, data: bytes, mode: int) -> None:
    """Write through a temporary file created with `mode` (a key is never readable by others, not even for
    a moment), then rename over the target."""
    temporary = path.with_name(path.name + ".tmp")
    descriptor = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        os.write(descriptor, data)
    finally:
        os.close(descriptor)
    os.chmod(temporary, mode)
    os.replace(temporary, path)


__all__ = [
    "KeysError",
    "access_rules",
    "add_drone",
    "drone_name",
    "ground_name",
    "init_swarm",
    "read_manifest",
    "revoke_drone",
]
