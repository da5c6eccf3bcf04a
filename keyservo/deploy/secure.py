"""``keyservo secure init DIR``: the files of secure mode (mutual TLS and the router's access policy).

It writes, with the ``cryptography`` package:
- ``ca.crt``/``ca.key``: the certificate authority (keep ``ca.key`` off the rig's hosts once the
  certificates are made);
- ``router.crt``/``router.key``: the router's certificate, naming ``--host`` names and addresses
  (default ``localhost`` and ``127.0.0.1``), also presented on router-to-router links;
- ``<identity>.crt``/``<identity>.key`` for camera, inpaint, detect, track, servo, robot_sim, recorder and
  operator: common name = the identity;
- ``router.json5``: a router config with mutual TLS and the access-control policy (``keyservo.deploy.policy``).

Private keys are written 0600. Each host needs ``ca.crt`` and the pair of the identities it runs.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from common.settings import ArgumentParser
from common.tls import CA, ROUTER_CONFIG, SecureFolder
from keyservo.deploy import certs
from keyservo.deploy.policy import IDENTITIES, ROUTER, access_control

HEADER = ("// keyservo secure router config (`keyservo secure init`): mutual TLS and the access policy.\n"
          "// `keyservo router --secure DIR` reads access_control from here and the certificates from DIR;\n"
          "// zenohd can run it as is: zenohd -c router.json5\n")


class SecureInitError(ValueError):
    """The folder cannot be initialised (it already holds a CA, or is not writable)."""


def router_config(folder: SecureFolder, listen: str = "tls/0.0.0.0:7447") -> dict:
    """A complete router config: TLS files by absolute path, mutual TLS, the policy, scouting off."""
    tls = {"root_ca_certificate": str(folder.ca.resolve()), "enable_mtls": True, "verify_name_on_connect": True,
           "listen_private_key": str(folder.key(ROUTER).resolve()),
           "listen_certificate": str(folder.cert(ROUTER).resolve()),
           "connect_private_key": str(folder.key(ROUTER).resolve()),
           "connect_certificate": str(folder.cert(ROUTER).resolve())}
    return {"mode": "router", "listen": {"endpoints": [listen]}, "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"tls": tls}}, "access_control": access_control()}


def is_complete(root: Path) -> bool:
    """Whether ``root`` holds every file secure mode reads (the CA, the router, each identity, the config)."""
    folder = SecureFolder(root)
    stems = (ROUTER, *IDENTITIES)
    return (folder.ca.is_file() and folder.router_config.is_file()
            and all(folder.cert(s).is_file() and folder.key(s).is_file() for s in stems))


def init(root: Path, hosts: tuple[str, ...] = certs.DEFAULT_HOSTS, force: bool = False) -> SecureFolder:
    """Make the CA, the router's and every identity's certificate, and ``router.json5`` in ``root``."""
    folder = SecureFolder(root)
    if folder.ca.exists() and not force:
        raise SecureInitError(f"{root} already holds a CA ({folder.ca}); use another folder, or --force to "
                              "replace every certificate (clients holding the old ones are then refused)")
    try:
        root.mkdir(parents=True, exist_ok=True)
        ca = certs.make_ca()
        certs.write_pair(root, CA, ca)
        certs.write_pair(root, ROUTER, certs.issue(ca, ROUTER, hosts=hosts, server=True))
        for ident in IDENTITIES:
            certs.write_pair(root, ident, certs.issue(ca, ident))
        folder.router_config.write_text(HEADER + json.dumps(router_config(folder), indent=2) + "\n")
    except OSError as exc:
        raise SecureInitError(f"cannot write {root}: {exc.strerror or exc}") from None
    return folder


def ensure(root: Path) -> SecureFolder:
    """``root`` as it is when complete, initialised when it holds no CA yet; SecureInitError when it is a
    partial folder (replacing its CA would lock out whoever holds its certificates)."""
    if is_complete(root):
        return SecureFolder(root)
    if SecureFolder(root).ca.exists():
        raise SecureInitError(f"--secure-dir {root}: some certificates are missing; "
                              f"remake them all with `keyservo secure init {root} --force`")
    return init(root)


def rig_folder(secure: bool, secure_dir: str, run_dir: Path) -> str | None:
    """The secure folder of a local rig (``up``/``bench --secure``): ``secure_dir`` (the caller's path), else
    ``<run_dir>/secure``; made when it holds no CA yet. None for a plain rig (neither is set)."""
    if not (secure or secure_dir):
        return None
    root = Path(os.path.abspath(secure_dir)) if secure_dir else run_dir / "secure"
    return str(ensure(root).root)


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="keyservo secure", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="verb", required=True, metavar="init")
    p = sub.add_parser("init", help="make a CA, the router's and every identity's certificate, the router config")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--host", action="append", default=[], metavar="NAME",
                   help="a host name or IP address the router is reached by (repeatable; default "
                        f"{' and '.join(certs.DEFAULT_HOSTS)}; the defaults stay when you add some)")
    p.add_argument("--force", action="store_true", help="replace the certificates of a folder that has some")
    args = parser.parse_args(argv)
    hosts = tuple(dict.fromkeys([*certs.DEFAULT_HOSTS, *args.host]))
    try:
        folder = init(Path(args.dir), hosts=hosts, force=args.force)
    except SecureInitError as exc:
        print(f"keyservo secure init: error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {folder.root}: ca.crt, router.crt (hosts {', '.join(hosts)}), {ROUTER_CONFIG}, "
          f"and a certificate for each of {', '.join(IDENTITIES)} (private keys 0600)")
    print(f"router:  keyservo router --secure {folder.root} --listen tls/0.0.0.0:7447")
    print(f"service: keyservo run servo --secure {folder.root} --connect tls/{hosts[-1]}:7447")
    return 0


if __name__ == "__main__":
    sys.exit(main())
