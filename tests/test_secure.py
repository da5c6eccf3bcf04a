"""Secure mode: `secure init`'s files, and what a real secure router (mutual TLS + the policy) refuses.

The router and robot_sim are real processes (``keyservo router --secure``, ``keyservo run robot_sim
--secure``); the clients that try their luck are sessions of this test holding one certificate each.
"""

from __future__ import annotations

import json
import shutil
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from common import keys
from common.messages import JointCommand, JointState
from common.tls import SecureFolder
from common.zenoh_session import LocalNetwork, ZenohSettings, free_port, open_session
from keyservo.deploy import certs, secure
from keyservo.deploy.policy import IDENTITIES, PUTS, owners
from keyservo.rig.pipeline import Pipeline, child_env, query_stats
from keyservo.rig.router import HubRouter

RIG = keys.DEFAULT_RIG
PLANAR3 = ["planar_joint1", "planar_joint2", "planar_joint3"]


def _cn(cert: x509.Certificate) -> str:
    return cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value


def test_secure_init_writes_a_ca_a_router_and_one_certificate_per_identity(tmp_path: Path) -> None:
    root = tmp_path / "sec"
    assert secure.main(["init", str(root), "--host", "robot.lan", "--host", "10.0.0.7"]) == 0
    folder = SecureFolder(root)
    ca = x509.load_pem_x509_certificate(folder.ca.read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for ident in ("router", *IDENTITIES):
        cert = x509.load_pem_x509_certificate(folder.cert(ident).read_bytes())
        assert _cn(cert) == ident
        cert.verify_directly_issued_by(ca)            # raises unless the CA signed it
        assert stat.S_IMODE(folder.key(ident).stat().st_mode) == 0o600, ident
    assert stat.S_IMODE((root / "ca.key").stat().st_mode) == 0o600
    router = x509.load_pem_x509_certificate(folder.cert("router").read_bytes())
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {"localhost", "robot.lan"} <= set(san.get_values_for_type(x509.DNSName))
    assert {"127.0.0.1", "10.0.0.7"} <= {str(ip) for ip in san.get_values_for_type(x509.IPAddress)}
    eku = router.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert ExtendedKeyUsageOID.SERVER_AUTH in eku and ExtendedKeyUsageOID.CLIENT_AUTH in eku
    servo_eku = x509.load_pem_x509_certificate(folder.cert("servo").read_bytes()).extensions.get_extension_for_class(
        x509.ExtendedKeyUsage).value
    assert list(servo_eku) == [ExtendedKeyUsageOID.CLIENT_AUTH]
    policy = folder.access_control()
    assert policy["enabled"] and policy["default_permission"] == "deny"
    assert all("egress" not in r["flows"] or r["permission"] == "allow" for r in policy["rules"])
    zenoh.Config.from_file(str(folder.router_config))   # zenoh itself reads the written router config
    assert secure.main(["init", str(root)]) == 1          # never replaces a CA unless told to


def test_the_policy_gives_each_key_to_the_design_s_identity_only() -> None:
    assert owners(keys.SERVO_COMMAND) == ("servo",)
    assert owners(keys.ROBOT_STATE) == owners(keys.ROBOT_STATUS) == ("robot_sim",)   # a real driver's identity too
    assert owners(keys.CAMERA_IMAGE) == owners(keys.CAMERA_TRUTH) == ("camera",)
    assert set(owners(keys.SERVO_GOAL)) == {"detect", "operator"}
    assert owners(keys.GOAL_IMAGE) == ("operator",)
    assert PUTS["recorder"] == ()
    for stream in (*keys.STREAMS, *keys.INTERNAL_STREAMS):
        assert owners(stream), f"nobody may put {stream}"


# -- a real secure router and robot_sim ----------------------------------------------------------


@pytest.fixture(scope="module")
def secure_rig(tmp_path_factory):
    """(network, folder, pipeline): a secure router on a free port and a planar3 robot_sim, both processes."""
    root = tmp_path_factory.mktemp("secure")
    folder = secure.init(root / "sec")
    network = LocalNetwork(hub_port=free_port(), secure=str(folder.root))
    with HubRouter(network, log_dir=root), Pipeline(network, log_dir=root) as pipe, \
            open_session(network.launcher()) as operator:
        pipe.start("robot_sim", ["--profile", "planar3", "--state-hz", "50"])
        pipe.wait_ready(operator)
        yield network, folder, pipe


def _client(network: LocalNetwork, folder: SecureFolder, identity: str) -> zenoh.Session:
    return open_session(ZenohSettings(mode="client", connect=(network.hub(),), secure=str(folder.root),
                                      identity=identity))


def _raw_tls(endpoint: str, ca: Path, cert: Path | None = None, key: Path | None = None) -> zenoh.Config:
    """A zenoh client config made by hand, past keyservo's own checks: what the router alone decides on."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    tls = {"root_ca_certificate": str(ca), "enable_mtls": cert is not None}
    if cert is not None:
        tls.update(connect_certificate=str(cert), connect_private_key=str(key))
    for name, value in tls.items():
        conf.insert_json5(f"transport/link/tls/{name}", json.dumps(value))
    return conf


class States:
    """robot/state as a session receives it: every q, and every raw payload."""

    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.q: list[np.ndarray] = []
        self.payloads: list[bytes] = []
        self._sub = session.declare_subscriber(keys.key(RIG, keys.ROBOT_STATE), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        with self.lock:
            self.payloads.append(payload)
            try:
                self.q.append(JointState.decode(payload).q.copy())
            except ValueError:
                pass

    def since(self, n: int) -> list[np.ndarray]:
        with self.lock:
            return self.q[n:]

    def count(self) -> int:
        with self.lock:
            return len(self.q)


def _command(session: zenoh.Session, qdot: float, duration_s: float) -> None:
    pub = session.declare_publisher(keys.key(RIG, keys.SERVO_COMMAND))
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        pub.put(JointCommand(names=PLANAR3, qdot=np.full(3, qdot)).encode())
        time.sleep(0.02)
    pub.undeclare()


def test_no_certificate_a_self_signed_one_or_plain_tcp_cannot_connect(secure_rig, tmp_path: Path) -> None:
    network, folder, _ = secure_rig
    hub, port = network.hub(), network.hub_port
    impostor = certs.self_signed("servo")
    certs.write_pair(tmp_path, "servo", impostor)
    for conf in (_raw_tls(hub, folder.ca),                                              # no certificate
                 _raw_tls(hub, folder.ca, tmp_path / "servo.crt", tmp_path / "servo.key"),  # self-signed
                 _raw_tls(f"tcp/127.0.0.1:{port}", folder.ca)):                            # plain tcp/
        with pytest.raises(zenoh.ZError):
            zenoh.open(conf).close()
    # a plain peer opens a session (zenoh retries in silence) yet neither hears nor reaches anyone
    plain = zenoh.Config()
    plain.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    plain.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(plain) as peer, _client(network, folder, "recorder") as recorder:
        heard = States(peer)
        _command(peer, 0.5, 1.0)
        assert heard.count() == 0, "a plain peer received robot/state from the secure router"
        assert query_stats(recorder, RIG, "robot_sim")["received"] == 0


def _cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "keyservo.cli", *args], env=child_env(), capture_output=True,
                          text=True, timeout=timeout)


def test_each_refusal_gets_one_line_that_names_it(secure_rig, tmp_path: Path) -> None:
    network, folder, _ = secure_rig
    hub = network.hub()
    bare = tmp_path / "bare"            # the CA only: no certificate of its own
    bare.mkdir()
    shutil.copy(folder.ca, bare / "ca.crt")
    forged = tmp_path / "forged"        # the CA and a self-signed servo certificate
    shutil.copytree(bare, forged)
    certs.write_pair(forged, "servo", certs.self_signed("servo"))
    other = secure.init(tmp_path / "other").root   # a complete folder from another CA
    cases = [(["run", "servo", "--profile", "planar3", "--secure", str(bare), "--connect", hub], "no certificate"),
             (["run", "servo", "--profile", "planar3", "--secure", str(forged), "--connect", hub], "self-signed"),
             (["run", "servo", "--profile", "planar3", "--secure", str(other), "--connect", hub], "wrong CA"),
             (["goal", "--random", "0", "--profile", "planar3", "--secure", str(bare), "--connect", hub],
              "no certificate for identity 'operator'"),
             (["record", str(tmp_path / "x.mcap"), "--secure", str(bare), "--connect", hub],
              "no certificate for identity 'recorder'"),
             (["record", str(tmp_path / "x.mcap"), "--connect", f"tcp/127.0.0.1:{network.hub_port}"], "TLS router"),
             (["run", "servo", "--secure", str(folder.root), "--connect", f"tcp/127.0.0.1:{network.hub_port}"],
              "tls/127.0.0.1")]
    for args, says in cases:
        out = _cli(*args)
        lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
        assert out.returncode != 0 and lines, (args, out.stderr)
        assert says in lines[-1] and "Traceback" not in out.stderr, (args, out.stderr)


def test_only_servo_moves_the_arm_and_only_robot_sim_reports_its_state(secure_rig) -> None:
    network, folder, _ = secure_rig
    with _client(network, folder, "recorder") as recorder, _client(network, folder, "camera") as camera, \
            _client(network, folder, "operator") as operator, _client(network, folder, "servo") as servo:
        states = States(recorder)
        deadline = time.monotonic() + 10
        while states.count() < 5 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert states.count() >= 5, "the recorder identity hears no robot/state"
        q0 = states.since(states.count() - 1)[0]
        # the camera identity commands the arm at rest: nothing reaches robot_sim, nothing moves
        n = states.count()
        _command(camera, 0.5, 1.0)
        time.sleep(0.3)
        assert query_stats(recorder, RIG, "robot_sim")["received"] == 0
        moved = max(float(np.max(np.abs(q - q0))) for q in states.since(n))
        assert moved <= 1e-4, f"the arm moved {moved} rad on the camera's command"
        # the operator identity fakes robot/state: no subscriber receives it
        fake = JointState(seq=999_999, names=PLANAR3, q=np.full(3, 1.0), qdot=np.zeros(3)).encode()
        pub = operator.declare_publisher(keys.key(RIG, keys.ROBOT_STATE))
        for _ in range(20):
            pub.put(fake)
            time.sleep(0.02)
        time.sleep(0.3)
        with states.lock:
            leaked = sum(p == fake for p in states.payloads)
        assert leaked == 0, f"the operator's robot/state reached a subscriber {leaked} times"
        # the servo identity still drives the arm
        n = states.count()
        _command(servo, 0.5, 0.6)
        time.sleep(0.3)
        assert query_stats(recorder, RIG, "robot_sim")["received"] > 0
        moved = max(float(np.max(np.abs(q - q0))) for q in states.since(n))
        assert moved > 0.05, f"the servo's command moved the arm only {moved} rad"


def test_up_secure_runs_the_whole_rig_over_mutual_tls_and_converges(tmp_path: Path) -> None:
    out = _cli("up", "--secure", "--profile", "planar3", "--duration", "40", "--out", str(tmp_path / "run"),
               "--listen", f"tcp/127.0.0.1:{free_port()}", "--quiet", "--no-report", timeout=240)
    assert out.returncode == 0, out.stderr[-3000:]
    run = tmp_path / "run"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["converged"], summary
    assert secure.is_complete(run / "secure") and (run / "logs" / "router.log").is_file()


def test_a_secure_router_without_its_folder_says_how_to_make_one(tmp_path: Path) -> None:
    out = _cli("router", "--secure", str(tmp_path / "nope"))
    assert out.returncode == 2 and "keyservo secure init" in out.stderr.strip().splitlines()[-1], out.stderr
