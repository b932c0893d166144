"""TLS, mutual TLS and the API key against a real server (certificates made in the test)."""

from __future__ import annotations

import datetime
import ipaddress

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

import grvln

from helpers import panorama


def _key():
    return ec.generate_private_key(ec.SECP256R1())


def _pem_key(key) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _cert(subject: str, key, issuer=None, issuer_key=None, ca=False, server=False):
    now = datetime.datetime.now(datetime.timezone.utc)
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)])
    b = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(issuer.subject if issuer else name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True)
    )
    if server:
        b = b.add_extension(
            x509.SubjectAlternativeName([x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
            critical=False,
        )
    return b.sign(issuer_key or key, hashes.SHA256())


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki")
    ca_key = _key()
    ca = _cert("test CA", ca_key, ca=True)
    srv_key = _key()
    srv = _cert("localhost", srv_key, ca, ca_key, server=True)
    cli_key = _key()
    cli = _cert("robot", cli_key, ca, ca_key)
    other_key = _key()
    other_ca = _cert("another CA", other_key, ca=True)
    files = {
        "ca": ca.public_bytes(serialization.Encoding.PEM),
        "other_ca": other_ca.public_bytes(serialization.Encoding.PEM),
        "server": srv.public_bytes(serialization.Encoding.PEM),
        "server_key": _pem_key(srv_key),
        "client": cli.public_bytes(serialization.Encoding.PEM),
        "client_key": _pem_key(cli_key),
    }
    for name, data in files.items():
        (d / f"{name}.pem").write_bytes(data)
    return d


def _one_step(nav):
    dim = nav.model_info().feature_size
    with nav.start_episode("walk to the stairs") as ep:
        return ep.step(panorama(dim), heading=0.0, elevation=0.0, candidates=[grvln.Candidate(12, 0.0, 0.0, "x")])


def test_tls_with_api_key(start_server, pki):
    s = start_server(
        "--tls-cert",
        str(pki / "server.pem"),
        "--tls-key",
        str(pki / "server_key.pem"),
        "--api-key",
        "tls-test-api-key-0123",
    )
    # the CA as a path, the https:// scheme
    with grvln.Navigator(f"https://{s.addr}", tls_ca=pki / "ca.pem", api_key="tls-test-api-key-0123") as nav:
        assert _one_step(nav).step == 1
    # the CA as bytes, TLS chosen by tls_ca alone, the DNS name of the certificate
    with grvln.Navigator(
        f"localhost:{s.port}", tls_ca=(pki / "ca.pem").read_bytes(), api_key="tls-test-api-key-0123"
    ) as nav:
        assert _one_step(nav).step == 1
    with grvln.Navigator(f"https://{s.addr}", tls_ca=pki / "ca.pem", api_key="wrong") as nav:
        with pytest.raises(grvln.Unauthenticated):
            nav.model_info()
    # another CA's certificate is not trusted; plaintext to the TLS port fails
    with grvln.Navigator(
        f"https://{s.addr}", tls_ca=pki / "other_ca.pem", api_key="tls-test-api-key-0123", retries=0
    ) as nav:
        with pytest.raises(grvln.Unavailable):
            nav.model_info()
    with grvln.Navigator(s.addr, api_key="tls-test-api-key-0123", retries=0) as nav:
        with pytest.raises(grvln.NavigatorError):
            nav.model_info()


def test_mutual_tls(start_server, pki):
    s = start_server(
        "--tls-cert",
        str(pki / "server.pem"),
        "--tls-key",
        str(pki / "server_key.pem"),
        "--tls-client-ca",
        str(pki / "ca.pem"),
    )
    with grvln.Navigator(
        f"https://{s.addr}", tls_ca=pki / "ca.pem", tls_cert=pki / "client.pem", tls_key=pki / "client_key.pem"
    ) as nav:
        assert _one_step(nav).step == 1
    with grvln.Navigator(f"https://{s.addr}", tls_ca=pki / "ca.pem", retries=0) as nav:
        with pytest.raises(grvln.Unavailable):
            nav.model_info()


def test_connection_settings_are_checked():
    with pytest.raises(grvln.InvalidArgument, match="tls_cert and tls_key"):
        grvln.Navigator("https://127.0.0.1:1", tls_cert=b"x")
    with pytest.raises(grvln.InvalidArgument, match="need TLS"):
        grvln.Navigator("127.0.0.1:1", tls_cert=b"x", tls_key=b"y")
    with pytest.raises(grvln.InvalidArgument, match="plaintext"):
        grvln.Navigator("http://127.0.0.1:1", tls_ca=b"x")
    with pytest.raises(grvln.InvalidArgument, match="tls_ca: cannot read"):
        grvln.Navigator("https://127.0.0.1:1", tls_ca="/no/such/ca.pem")
    with pytest.raises(grvln.InvalidArgument, match="api_key"):
        grvln.Navigator("127.0.0.1:1", api_key="has space")
