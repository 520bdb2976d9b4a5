"""`flightstack keys`: the swarm folder's files and their permissions, certificates that chain to the swarm's
CA with the names the access rules match, distinct MAVLink keys, adding and revoking drones, refusals with
exit 2; and `zenoh_config(credentials=...)` refusing what would weaken a secured session."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec

from flightstack import cli
from flightstack.ground.keys import (
    KeysError,
    access_rules,
    add_drone,
    drone_name,
    init_swarm,
    read_manifest,
    revoke_drone,
)
from flightstack.peer import security_line, zenoh_config
from flightstack.signing import read_key


@pytest.fixture(scope="module")
def swarm(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("keys") / "demo-swarm"
    init_swarm(folder, "demo", 3)
    return folder


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def certificate(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def common_name(cert: x509.Certificate) -> str:
    return str(cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value)


def test_a_new_swarm_folder_holds_every_nodes_files_with_private_keys_kept_private(swarm: Path) -> None:
    manifest = read_manifest(swarm)
    assert manifest["swarm"] == "demo" and manifest["drones"] == [0, 1, 2] and manifest["revoked"] == []
    assert mode(swarm / "ca" / "ca.key") == 0o600 and mode(swarm / "ca") == 0o700
    for node in ("ground", "drone_0", "drone_1", "drone_2"):
        folder = swarm / node
        assert mode(folder) == 0o700 and mode(folder / "key.pem") == 0o600, node
        assert {p.name for p in folder.iterdir()} >= {"ca.pem", "cert.pem", "key.pem", "access.json"}
        assert not (folder / "ca.key").exists()  # the authority's key never goes onto a node
    assert mode(swarm / "drone_1" / "mavlink.key") == 0o600
    keys = {read_key(swarm / f"drone_{k}" / "mavlink.key") for k in range(3)}
    assert len(keys) == 3 and all(len(k) == 32 for k in keys)  # one secret per vehicle
    assert not (swarm / "ground" / "mavlink.key").exists()


def test_every_certificate_chains_to_the_swarm_ca_under_the_name_the_rules_match(swarm: Path) -> None:
    ca = certificate(swarm / "ca" / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for k in range(3):
        cert = certificate(swarm / f"drone_{k}" / "cert.pem")
        assert common_name(cert) == drone_name("demo", k) == f"drone-{k}.demo"
        ca.public_key().verify(cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(cert.signature_hash_algorithm))
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        assert (swarm / f"drone_{k}" / "ca.pem").read_bytes() == (swarm / "ca" / "ca.pem").read_bytes()
    assert common_name(certificate(swarm / "ground" / "cert.pem")) == "ground.demo"


def test_the_access_rules_deny_by_default_and_give_each_drone_its_own_keys_only() -> None:
    rules = access_rules("demo", [0, 4])
    assert rules["enabled"] and rules["default_permission"] == "deny"
    by_id = {r["id"]: r for r in rules["rules"]}
    assert by_id["drone-4"]["key_exprs"] == [
        "swarm/v1/demo/state/4",
        "swarm/v1/demo/progress/4",
        "swarm/v1/demo/ready/4",
    ]
    assert by_id["drone-4"]["flows"] == ["ingress"] and by_id["drone-4"]["messages"] == ["put"]
    assert by_id["ground"]["key_exprs"] == [
        "swarm/v1/demo/launch", "swarm/v1/demo/go", "swarm/v1/demo/stop", "swarm/v1/demo/estop"
    ]  # fmt: skip
    subjects = {s["id"]: s["cert_common_names"] for s in rules["subjects"]}
    assert subjects == {"ground": ["ground.demo"], "drone-0": ["drone-0.demo"], "drone-4": ["drone-4.demo"]}
    ingress_puts = [
        k for r in rules["rules"] if "put" in r["messages"] and "ingress" in r["flows"] for k in r["key_exprs"]
    ]
    assert not [k for k in ingress_puts if "estop" in k and k not in by_id["ground"]["key_exprs"]]  # no drone's


def test_adding_and_revoking_drones(tmp_path: Path) -> None:
    folder = tmp_path / "s"
    init_swarm(folder, "blue", 2)
    add_drone(folder, 7)
    assert read_manifest(folder)["drones"] == [0, 1, 7]
    assert common_name(certificate(folder / "drone_7" / "cert.pem")) == "drone-7.blue"
    rules = json.loads((folder / "drone_0" / "access.json").read_text())  # every member's copy is updated
    assert "drone-7" in {s["id"] for s in rules["subjects"]}
    with pytest.raises(KeysError, match="already has credentials"):
        add_drone(folder, 7)
    revoke_drone(folder, 1)
    manifest = read_manifest(folder)
    assert manifest["drones"] == [0, 7] and manifest["revoked"] == [1]
    for copy in (folder / "access.json", folder / "ground" / "access.json", folder / "drone_7" / "access.json"):
        assert "drone-1" not in {s["id"] for s in json.loads(copy.read_text())["subjects"]}
    with pytest.raises(KeysError, match="was revoked"):
        add_drone(folder, 1)
    with pytest.raises(KeysError, match="has no credentials"):
        revoke_drone(folder, 3)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["keys", "init", "--swarm", "a/b", "--drones", "2", "--out", "{tmp}/x"], "swarm name"),
        (["keys", "init", "--swarm", "demo", "--drones", "2", "--out", "{swarm}"], "already holds a swarm"),
        (["keys", "add", "--dir", "{tmp}", "--drone", "1"], "no swarm.json"),
        (["keys", "revoke", "--dir", "{swarm}", "--drone", "9"], "has no credentials"),
    ],
)
def test_refusals_exit_2_naming_the_problem(argv, message, swarm: Path, tmp_path: Path, capsys) -> None:
    argv = [part.format(tmp=tmp_path, swarm=swarm) for part in argv]
    assert cli.main(argv) == 2
    assert message in capsys.readouterr().err


def test_keys_show_prints_the_manifest(swarm: Path, capsys) -> None:
    assert cli.main(["keys", "show", "--dir", str(swarm), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["drones"] == [0, 1, 2]


def test_a_secured_config_refuses_what_would_weaken_it(swarm: Path, tmp_path: Path) -> None:
    node = swarm / "drone_0"
    zenoh_config(("tls/127.0.0.1:7447",), (), credentials=node)  # the good case builds
    with pytest.raises(ValueError, match="every endpoint is TLS"):
        zenoh_config(("tcp/127.0.0.1:7447",), (), credentials=node)
    weak = tmp_path / "weak"
    weak.mkdir()
    for name in ("ca.pem", "cert.pem", "key.pem", "access.json"):
        (weak / name).write_bytes((node / name).read_bytes())
    (weak / "key.pem").chmod(0o644)
    with pytest.raises(ValueError, match="readable by others"):
        zenoh_config(("tls/127.0.0.1:7447",), (), credentials=weak)
    (weak / "key.pem").chmod(0o600)
    (weak / "access.json").write_text(json.dumps(access_rules("demo", [0]) | {"default_permission": "allow"}))
    with pytest.raises(ValueError, match="deny by default"):
        zenoh_config(("tls/127.0.0.1:7447",), (), credentials=weak)
    (weak / "access.json").unlink()
    with pytest.raises(ValueError, match=r"lack \['access.json'\]"):
        zenoh_config(("tls/127.0.0.1:7447",), (), credentials=weak)
    assert "mutual TLS as drone-0.demo" in security_line(node)
    assert "no authentication" in security_line(None)
