"""Secure mode's files and why a TLS link failed, said in one line.

A secure folder (``keyservo secure init DIR``) holds ``ca.crt``, the router's ``router.crt``/``router.key``,
one ``<identity>.crt``/``<identity>.key`` per identity (a service's name, ``operator``, ``recorder``) and the
router's config with its access-control policy, ``router.json5``. The rules:

- before a session opens, :func:`check_identity` reads the identity's certificate and key against the
  folder's CA and names what is wrong: no certificate, not a certificate, a key that is not its key, a
  self-signed certificate or one from another CA, a common name that is not the identity, expired;
- when zenoh still cannot connect (its own error names none of these), :func:`diagnose` probes the
  endpoint: no router there, the router's certificate is from another CA (or does not name the host),
  the router refused our certificate, a router that speaks plain TCP, or a plain ``tcp/`` client
  talking to a TLS router.
"""

from __future__ import annotations

import datetime
import json
import socket
import ssl
from dataclasses import dataclass
from pathlib import Path

CA = "ca"
ROUTER = "router"
ROUTER_CONFIG = "router.json5"
PROBE_TIMEOUT_S = 2.0
VERDICT_TIMEOUT_S = 0.5  # after the handshake, how long a TLS 1.3 server has to refuse our certificate


class LinkError(RuntimeError):
    """A session cannot open or connect; the message says why in one line, and what to do."""


@dataclass(frozen=True)
class SecureFolder:
    """Where each file of a secure folder is."""

    root: Path

    @property
    def ca(self) -> Path:
        return self.root / f"{CA}.crt"

    def cert(self, identity: str) -> Path:
        return self.root / f"{identity}.crt"

    def key(self, identity: str) -> Path:
        return self.root / f"{identity}.key"

    @property
    def router_config(self) -> Path:
        return self.root / ROUTER_CONFIG

    def access_control(self) -> dict:
        """The policy the router enforces: ``access_control`` of ``router.json5`` (JSON with ``//`` comment lines)."""
        path = self.router_config
        if not path.is_file():
            raise LinkError(f"{path} is missing: make the folder with `keyservo secure init {self.root}`")
        try:
            text = "\n".join(ln for ln in path.read_text().splitlines() if not ln.lstrip().startswith("//"))
            section = json.loads(text)["access_control"]
        except (ValueError, KeyError) as exc:
            raise LinkError(f"{path}: no readable access_control section ({exc})") from None
        if not isinstance(section, dict) or not section.get("enabled"):
            raise LinkError(f"{path}: access_control must be enabled in secure mode")
        return section


def _remedy(folder: SecureFolder) -> str:
    return f"make it with `keyservo secure init {folder.root}` (or copy it from the folder that made the CA)"


def _common_name(cert) -> str:
    from cryptography.x509.oid import NameOID

    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else ""


def check_identity(folder: SecureFolder, identity: str) -> None:
    """Raise :class:`LinkError` naming the fault when ``identity``'s certificate cannot pass the router's check."""
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives import serialization

    cert_path, key_path = folder.cert(identity), folder.key(identity)
    if not folder.ca.is_file():
        raise LinkError(f"no CA certificate: {folder.ca} is missing; {_remedy(folder)}")
    if not cert_path.is_file():
        raise LinkError(f"no certificate for identity {identity!r}: {cert_path} is missing; {_remedy(folder)}")
    if not key_path.is_file():
        raise LinkError(f"no private key for identity {identity!r}: {key_path} is missing; {_remedy(folder)}")
    try:
        ca = x509.load_pem_x509_certificate(folder.ca.read_bytes())
    except ValueError:
        raise LinkError(f"bad CA certificate: {folder.ca} is not a PEM certificate") from None
    try:
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
    except ValueError:
        raise LinkError(f"bad certificate: {cert_path} is not a PEM certificate") from None
    try:
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    except (ValueError, TypeError) as exc:
        raise LinkError(f"bad private key: {key_path} is not an unencrypted PEM key ({exc})") from None
    spki = serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
    if key.public_key().public_bytes(*spki) != cert.public_key().public_bytes(*spki):
        raise LinkError(f"bad certificate: {key_path} is not the private key of {cert_path}")
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        what = ("self-signed" if cert.issuer == cert.subject
                else f"issued by {cert.issuer.rfc4514_string()!r} (wrong CA)")
        raise LinkError(f"bad certificate: {cert_path} is {what}, not signed by the CA {folder.ca}: "
                        "the router will refuse it") from None
    if (cn := _common_name(cert)) != identity:
        raise LinkError(f"bad certificate: {cert_path} is for {cn!r}, not {identity!r}")
    now = datetime.datetime.now(datetime.UTC)
    for path, c in ((folder.ca, ca), (cert_path, cert)):
        if not c.not_valid_before_utc <= now <= c.not_valid_after_utc:
            raise LinkError(f"bad certificate: {path} is valid from {c.not_valid_before_utc:%Y-%m-%d} "
                            f"to {c.not_valid_after_utc:%Y-%m-%d} only; {_remedy(folder)}")


def split_endpoint(endpoint: str) -> tuple[str, str, int]:
    """``tls/127.0.0.1:7447`` -> ``("tls", "127.0.0.1", 7447)`` (``[::1]`` hosts lose their brackets)."""
    proto, _, addr = endpoint.partition("/")
    addr = addr.split("#", 1)[0].split("?", 1)[0]
    host, _, port = addr.rpartition(":")
    return proto, host.strip("[]"), int(port) if port.isdigit() else -1


def _tls_probe(host: str, port: int, ctx: ssl.SSLContext) -> str:
    """One TLS handshake: 'unreachable', 'not-tls', 'server:<why>', 'client:<why>' or 'accepted'."""
    try:
        raw = socket.create_connection((host, port), timeout=PROBE_TIMEOUT_S)
    except OSError as exc:
        return f"unreachable:{exc.strerror or exc}"
    with raw:
        try:
            with ctx.wrap_socket(raw, server_hostname=host) as tls:
                tls.settimeout(VERDICT_TIMEOUT_S)
                try:
                    tls.recv(1)  # TLS 1.3: the server judges our certificate after the handshake
                except TimeoutError:
                    return "accepted"
                except ssl.SSLError as exc:
                    return f"client:{exc.reason or exc}"
                return "accepted"
        except ssl.SSLCertVerificationError as exc:
            return f"server:{exc.verify_message}"
        except ssl.SSLError as exc:
            reason = str(exc.reason or exc)
            if "ALERT" in reason.upper() or "CERTIFICATE" in reason.upper():
                return f"client:{reason}"
            return f"not-tls:{reason}"
        except (TimeoutError, ConnectionError, OSError) as exc:
            return f"not-tls:{exc}"


def _context(folder: SecureFolder | None, identity: str | None) -> ssl.SSLContext:
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    if folder is None:
        ctx.check_hostname, ctx.verify_mode = False, ssl.CERT_NONE
    else:
        ctx.load_verify_locations(cafile=str(folder.ca))
        if identity:
            ctx.load_cert_chain(str(folder.cert(identity)), str(folder.key(identity)))
    return ctx


def diagnose(endpoint: str, folder: SecureFolder | None, identity: str | None = None) -> str | None:
    """Why a session could not connect to ``endpoint``, in one line; None when the probe finds nothing wrong."""
    proto, host, port = split_endpoint(endpoint)
    if proto not in ("tcp", "tls") or port < 0:
        return None
    try:
        ctx = _context(folder if proto == "tls" else None, identity if proto == "tls" else None)
    except (ssl.SSLError, OSError) as exc:
        return f"cannot load the TLS files of {identity!r} from {folder.root if folder else '?'}: {exc}"
    verdict, _, why = _tls_probe(host, port, ctx).partition(":")
    if verdict == "unreachable":
        return f"no router at {endpoint} ({why}): start it first, or fix --connect"
    if proto == "tcp":
        if verdict == "not-tls":
            return None                  # a plain listener: the fault is elsewhere
        return (f"{endpoint} is a TLS router: a plain tcp/ client cannot join it; connect with "
                f"--secure DIR --connect tls/{host}:{port}")
    assert folder is not None
    if verdict == "not-tls":
        return (f"{endpoint} does not answer TLS: that router is not secure (start it with "
                f"`keyservo router --secure DIR`), or connect to it with tcp/ and no --secure")
    if verdict == "server":
        if "mismatch" in why.lower():
            return (f"the router's certificate does not name {host!r} ({why}): make the folder with "
                    f"`keyservo secure init DIR --host {host}`")
        return (f"wrong CA: the router at {endpoint} presents a certificate that {folder.ca} did not sign ({why}); "
                "use the secure folder the router's certificates came from")
    if verdict == "client":
        return (f"the router at {endpoint} refused the certificate of {identity!r} ({why}): wrong CA, "
                "the router trusts another one; use the secure folder the router's certificates came from")
    return None
