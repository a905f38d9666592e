"""``chronofleet deploy``: what it writes for a fleet description, and the descriptions it refuses.

The files are checked as Zenoh and ``cryptography`` read them (every config loads in Zenoh, every
certificate chains to the deployment's CA and names its session), not by comparing text.  That
the sessions really connect, and that the access-control lists really deny, is
tests/test_security.py's work, over real connections.
"""

from __future__ import annotations

import json
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from chronofleet.connection.fleet_description import FleetDescriptionError, fleet_description_from, read_fleet_description
from chronofleet.connection.deployment import Deployment

pytestmark = pytest.mark.slow  # every test here starts real processes (the `slow` marker, pyproject.toml)

REPO = Path(__file__).resolve().parent.parent

FLEET = {
    "fleet": "test",
    "auth": "mtls",
    "coordinator": {"endpoints": ["tls/127.0.0.1:7447"]},
    "robots": {"prefix": "r", "count": 3},
    "dispatchers": ["wms"],
    "observers": ["ops"],
    "routers": [{"name": "site-b", "endpoints": ["tls/site-b.example.net:7447"], "robots": ["b0", "b1"]}],
}


def deploy(tmp_path: Path, doc: dict, *extra: str) -> subprocess.CompletedProcess:
    (tmp_path / "fleet.yaml").write_text(yaml.safe_dump(doc))
    return subprocess.run([sys.executable, "-m", "chronofleet.coordinator.cli", "deploy", str(tmp_path / "fleet.yaml"),
                           "--out", str(tmp_path / "out"), *extra], cwd=REPO, capture_output=True, text=True,
                          timeout=60)


def load(path: Path) -> dict:
    """A written config as Zenoh sees it: it must load (an unknown key would raise), and each
    top-level section is read back through Zenoh."""
    config = zenoh.Config.from_file(str(path))
    sections = ("mode", "listen", "connect", "scouting", "transport", "access_control", "adminspace")
    return {s: json.loads(config.get_json(s)) for s in sections}


def given(entry: dict) -> dict:
    """An entry without the fields Zenoh fills in as null."""
    return {k: v for k, v in entry.items() if v is not None}


def names(cert: x509.Certificate) -> tuple[str, str]:
    cn = lambda n: n.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value  # noqa: E731
    return cn(cert.subject), cn(cert.issuer)


def test_one_folder_per_host_with_its_config_certificate_and_nothing_more(tmp_path):
    result = deploy(tmp_path, FLEET)
    assert result.returncode == 0, result.stderr
    out = tmp_path / "out"
    ca = x509.load_pem_x509_certificate((out / "ca" / "ca.crt").read_bytes())
    hosts = {"coordinator": "coordinator.json5", "routers/site-b": "router.json5", "dispatchers/wms": "dispatcher.json5",
             "observers/ops": "observer.json5", **{f"robots/{r}": "robot.json5" for r in ("r0", "r1", "r2", "b0", "b1")}}
    for folder, config_name in hosts.items():
        name = folder.rsplit("/", 1)[-1]
        files = {p.name for p in (out / folder).iterdir()}
        assert files == {config_name, "ca.crt", f"{name}.crt", f"{name}.key"}, folder
        cert = x509.load_pem_x509_certificate((out / folder / f"{name}.crt").read_bytes())
        cert.verify_directly_issued_by(ca)
        assert names(cert) == (name, names(ca)[0])
        assert stat.S_IMODE((out / folder / f"{name}.key").stat().st_mode) == 0o600
        config = load(out / folder / config_name)
        tls = config["transport"]["link"]["tls"]
        assert tls["enable_mtls"] is True, f"{folder}: without enable_mtls the certificate is never presented"
        assert config["transport"]["link"]["protocols"] == ["tls"]
        assert config["scouting"]["multicast"]["enabled"] is False
        for key in ("root_ca_certificate", "connect_certificate", "connect_private_key",
                    "listen_certificate", "listen_private_key"):
            if tls.get(key):
                assert Path(tls[key]).is_file() and Path(tls[key]).is_absolute(), (folder, key)
    assert not list((out / "coordinator").glob("ca.key")), "the CA's key goes to no host"
    site_cert = x509.load_pem_x509_certificate((out / "routers/site-b/site-b.crt").read_bytes())
    sans = site_cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert sans.get_values_for_type(x509.DNSName) == ["site-b.example.net"]
    coordinator_cert = x509.load_pem_x509_certificate((out / "coordinator/coordinator.crt").read_bytes())
    usages = coordinator_cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert ExtendedKeyUsageOID.SERVER_AUTH in usages
    robot = load(out / "robots/b0/robot.json5")
    assert robot["connect"]["endpoints"] == ["tls/site-b.example.net:7447"], "a site's robots connect to its router"
    assert robot["transport"]["link"]["tx"]["lease"] == 2000
    site = load(out / "routers/site-b/router.json5")
    assert site["mode"] == "router" and site["connect"]["endpoints"] == ["tls/127.0.0.1:7447"]


def test_each_router_pins_each_of_its_robots_to_its_own_keys(tmp_path):
    assert deploy(tmp_path, FLEET).returncode == 0
    out = tmp_path / "out"
    acl = load(out / "coordinator/coordinator.json5")["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    subjects = {s["id"]: given(s) for s in acl["subjects"]}
    assert subjects["robot-r1"] == {"id": "robot-r1", "cert_common_names": ["r1"]}
    assert subjects["router-site-b"]["cert_common_names"] == ["site-b"]
    assert "robot-b0" not in subjects, "the site's robots are pinned by the site's router"
    rules = {r["id"]: r for r in acl["rules"]}
    policies = {p["id"]: p for p in acl["policies"]}
    r1_keys = {k for rid in policies["robot-r1"]["rules"] for k in rules[rid]["key_exprs"]}
    assert not any("/r2/" in k or "/r0/" in k for k in r1_keys)
    assert "chronofleet/test/tasks" not in r1_keys and "chronofleet/test/timeline" not in r1_keys
    puts = {k for rid in policies["robot-r1"]["rules"] if rules[rid]["messages"] == ["put"]
            and rules[rid]["flows"] == ["ingress"] for k in rules[rid]["key_exprs"]}
    assert puts == {"chronofleet/test/robots/r1/progress"}
    observer_messages = {m for rid in policies["observers"]["rules"] if rules[rid]["flows"] == ["ingress"]
                         for m in rules[rid]["messages"]}
    assert not observer_messages & {"put", "delete", "liveliness_token", "declare_queryable"}, "an observer only reads"
    site_acl = load(out / "routers/site-b/router.json5")["access_control"]
    site_subjects = {s["id"]: given(s) for s in site_acl["subjects"]}
    assert set(site_subjects) == {"robot-b0", "robot-b1", "coordinator"}
    assert site_subjects["coordinator"] == {"id": "coordinator", "cert_common_names": ["coordinator"]}


def test_password_mode_gives_each_session_a_user_and_each_router_its_dictionary(tmp_path):
    assert deploy(tmp_path, {**FLEET, "auth": "password"}).returncode == 0
    out = tmp_path / "out"
    users = dict(line.split(":", 1) for line in (out / "coordinator/credentials.txt").read_text().splitlines())
    assert set(users) == {"r0", "r1", "r2", "wms", "ops", "site-b"}
    site_users = dict(line.split(":", 1) for line in (out / "routers/site-b/credentials.txt").read_text().splitlines())
    assert set(site_users) == {"b0", "b1"}
    robot = load(out / "robots/r1/robot.json5")
    assert given(robot["transport"]["auth"]["usrpwd"]) == {"user": "r1", "password": users["r1"]}
    assert not (out / "robots/r1/r1.key").exists()
    site = load(out / "routers/site-b/router.json5")["transport"]["auth"]["usrpwd"]
    assert (site["user"], site["password"]) == ("site-b", users["site-b"])
    for secret in (out / "coordinator/credentials.txt", out / "robots/r1/robot.json5"):
        assert stat.S_IMODE(secret.stat().st_mode) == 0o600
    acl = load(out / "coordinator/coordinator.json5")["access_control"]
    assert {"id": "robot-r1", "usernames": ["r1"]} in map(given, acl["subjects"])
    site_acl = load(out / "routers/site-b/router.json5")["access_control"]
    assert {"id": "coordinator", "cert_common_names": ["coordinator"]} in map(given, site_acl["subjects"]), \
        "a site router knows the coordinator by the certificate it checked, whatever the clients show"


def test_install_dir_names_where_the_files_will_be(tmp_path):
    assert deploy(tmp_path, FLEET, "--install-dir", "/etc/chronofleet").returncode == 0
    tls = load(tmp_path / "out/robots/r1/robot.json5")["transport"]["link"]["tls"]
    assert tls["connect_certificate"] == "/etc/chronofleet/r1.crt"
    assert tls["root_ca_certificate"] == "/etc/chronofleet/ca.crt"


@pytest.mark.parametrize("change, message", [
    ({"auth": "kerberos"}, "auth: 'kerberos' is neither mtls nor password"),
    ({"coordinator": {"endpoints": ["tcp/127.0.0.1:7447"]}}, "is not tls/HOST:PORT"),
    ({"coordinator": {}}, "coordinator.endpoints: give at least one"),
    ({"robots": ["r0", "r0"]}, "'r0' is named twice"),
    ({"observers": ["wms"]}, "'wms' is named twice (dispatchers and observers)"),
    ({"robots": ["r/1"]}, "'r/1' is not a name"),
    ({"robots": {"prefix": "r"}}, "{prefix: r, count: N}"),
    ({"robots": [], "routers": []}, "no robot in the fleet"),
    ({"fleets": "x"}, "unknown field(s) fleets"),
])
def test_a_description_that_cannot_be_deployed_is_one_line(tmp_path, change, message):
    with pytest.raises(FleetDescriptionError) as caught:
        fleet_description_from({**FLEET, **change})
    assert message in str(caught.value)
    result = deploy(tmp_path, {**FLEET, **change})
    assert result.returncode == 2 and result.stderr.count("\n") == 1, result.stderr
    assert result.stderr.startswith(f"chronofleet deploy: error: {tmp_path / 'fleet.yaml'}: ")
    assert not (tmp_path / "out").exists()


def test_it_never_overwrites_a_deployment(tmp_path):
    assert deploy(tmp_path, FLEET).returncode == 0
    again = deploy(tmp_path, FLEET)
    assert again.returncode == 2 and "exists and is not an empty folder" in again.stderr
    with pytest.raises(FleetDescriptionError, match="no such file"):
        read_fleet_description(tmp_path / "none.yaml")


def test_the_certificates_are_fresh_for_each_deployment(tmp_path):
    description = fleet_description_from(FLEET)
    a, b = Deployment(description, tmp_path / "a"), Deployment(description, tmp_path / "b")
    assert a.ca.issued.certificate_pem != b.ca.issued.certificate_pem
