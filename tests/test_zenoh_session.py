"""common.zenoh_session: the ports of a local rig's listeners; in secure mode, what the settings accept and the
zenoh config they make."""

from __future__ import annotations

import argparse
import json
import socket

import pytest

from common.tls import LinkError, SecureFolder, check_identity, split_endpoint
from common.zenoh_session import (
    PORTS_FROM,
    LocalNetwork,
    ZenohSettings,
    add_zenoh_args,
    ephemeral_start,
    free_port,
    make_config,
    settings_from_args,
)
from keyservo.deploy import certs, secure


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> SecureFolder:
    return secure.init(tmp_path_factory.mktemp("z") / "sec")


def test_a_local_network_hands_its_services_distinct_ports_outside_the_kernels_range() -> None:
    """A launcher hands out a port per service before the service binds it: the ports must differ from each
    other and from the hub (the kernel's ``bind(0)`` repeats a just-closed port about once in 1,700 draws, which
    once failed CI), and lie below the ephemeral range, where no ``connect()`` can take one meanwhile."""
    network = LocalNetwork(hub_port=free_port())
    ports = [int(network.for_service(f"s{i}").listen[0].rsplit(":", 1)[1]) for i in range(300)]
    assert len(set(ports)) == len(ports) and network.hub_port not in ports
    assert max(ports + [network.hub_port]) < ephemeral_start()
    assert network.for_service("s7").listen == (f"tcp/127.0.0.1:{ports[7]}",)     # stable per service


def test_sibling_networks_on_one_hub_hand_out_distinct_ports() -> None:
    """Two rigs' launchers on one hub name the same services; their ports must differ all the same."""
    first = LocalNetwork(hub_port=free_port())
    second = first.sibling()
    assert second.hub() == first.hub() and second.ports is not first.ports
    ports = [int(net.for_service(f"s{i}").listen[0].rsplit(":", 1)[1]) for i in range(150) for net in (first, second)]
    assert len(set(ports)) == len(ports) and first.hub_port not in ports
    assert first.for_service("s3").listen != second.for_service("s3").listen


def test_free_port_skips_a_bound_port_and_the_excluded_ones() -> None:
    with socket.socket() as held:
        held.bind(("127.0.0.1", free_port()))
        taken = held.getsockname()[1]
        excluded = set(range(PORTS_FROM, ephemeral_start())) - {taken}   # leaves only the bound one in the range
        port = free_port(exclude=excluded)
        assert port != taken and port not in excluded


def _parse(*argv: str) -> ZenohSettings:
    parser = argparse.ArgumentParser()
    add_zenoh_args(parser, secure=True)
    return settings_from_args(parser.parse_args(list(argv)), identity="servo")


def test_secure_settings_are_a_tls_client_by_default_and_round_trip(folder) -> None:
    zs = _parse("--secure", str(folder.root), "--connect", "tls/127.0.0.1:7447")
    assert (zs.mode, zs.identity, zs.secure) == ("client", "servo", str(folder.root))
    assert _parse(*zs.to_args()) == zs
    assert _parse("--connect", "tcp/127.0.0.1:7447").mode == "peer"


@pytest.mark.parametrize("extra, says", [
    (["--connect", "tcp/127.0.0.1:7447"], "tls/127.0.0.1:7447"),
    (["--mode", "peer"], "--mode peer"),
])
def test_secure_settings_refuse_plain_endpoints_and_peers(folder, extra, says) -> None:
    with pytest.raises(ValueError, match=says):
        _parse("--secure", str(folder.root), *extra)


def test_a_missing_secure_folder_says_how_to_make_one(tmp_path) -> None:
    with pytest.raises(ValueError, match="keyservo secure init"):
        ZenohSettings(mode="client", secure=str(tmp_path / "nope"))


def test_config_holds_mutual_tls_and_for_a_router_the_policy(folder) -> None:
    client = make_config(ZenohSettings(mode="client", connect=("tls/127.0.0.1:7447",), secure=str(folder.root),
                                       identity="camera"))
    tls = json.loads(client.get_json("transport/link/tls"))
    assert tls["enable_mtls"] and tls["connect_certificate"].endswith("camera.crt")
    assert tls["root_ca_certificate"].endswith("ca.crt")
    router = make_config(LocalNetwork(hub_port=7447, secure=str(folder.root)).router("tcp/0.0.0.0:7447"))
    assert json.loads(router.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]
    assert json.loads(router.get_json("transport/link/tls"))["listen_certificate"].endswith("router.crt")
    assert json.loads(router.get_json("access_control"))["default_permission"] == "deny"


def test_a_local_secure_network_makes_every_service_a_client_under_its_own_name(folder) -> None:
    net = LocalNetwork(hub_port=7999, secure=str(folder.root))
    zs = net.for_service("track")
    assert (zs.mode, zs.connect, zs.identity) == ("client", ("tls/127.0.0.1:7999",), "track")
    assert net.launcher().identity == "operator"


def test_check_identity_names_the_fault(folder, tmp_path) -> None:
    check_identity(folder, "servo")
    mixed = SecureFolder(tmp_path)
    mixed.ca.write_bytes(folder.ca.read_bytes())
    mixed.cert("servo").write_bytes(folder.cert("camera").read_bytes())   # the camera's pair under servo's name
    mixed.key("servo").write_bytes(folder.key("camera").read_bytes())
    with pytest.raises(LinkError, match="is for 'camera', not 'servo'"):
        check_identity(mixed, "servo")
    mixed.key("servo").write_bytes(folder.key("servo").read_bytes())
    with pytest.raises(LinkError, match="is not the private key"):
        check_identity(mixed, "servo")
    certs.write_pair(tmp_path, "servo", certs.issue(certs.make_ca("another CA"), "servo"))
    with pytest.raises(LinkError, match="wrong CA"):
        check_identity(mixed, "servo")


def test_split_endpoint() -> None:
    assert split_endpoint("tls/127.0.0.1:7447") == ("tls", "127.0.0.1", 7447)
    assert split_endpoint("tls/[::1]:7447#iface=lo") == ("tls", "::1", 7447)
