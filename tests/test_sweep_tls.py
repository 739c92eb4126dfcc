"""A sweep on a Dask scheduler over TLS: certificates made here (a CA, the cluster's, a client's, and a stranger's
from another CA), a LocalCluster that requires them, and the attack it stops: on a plain tcp:// scheduler any
client that reaches the port runs code on the workers; on the tls:// one a client without a certificate of the
cluster's CA is refused, and the sweep with one runs."""
from __future__ import annotations

import asyncio
import datetime as dt
import ipaddress
import os
import ssl
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID
from distributed import Client, LocalCluster
from distributed.comm import connect
from distributed.security import Security

from hil.batch.engine import Engine, TlsFiles
from hil.batch.spec import load_spec
from hil.batch.sweep import run_sweep
from hil.errors import ConfigError

SPEC = """
seeds = [1, 2]
[set]
"run.duration_s" = 0.3
"""


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _cert(subject: str, key, issuer: str, issuer_key, *, ca: bool) -> x509.Certificate:
    now = dt.datetime.now(dt.timezone.utc)
    b = (x509.CertificateBuilder().subject_name(_name(subject)).issuer_name(_name(issuer))
         .public_key(key.public_key()).serial_number(x509.random_serial_number())
         .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=1))
         .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
    if not ca:
        b = b.add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost"),
                                                         x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                            critical=False)
    return b.sign(issuer_key, hashes.SHA256())


def _write(folder: Path, name: str, cert: x509.Certificate, key) -> tuple[Path, Path]:
    c, k = folder / f"{name}.pem", folder / f"{name}.key"
    c.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    k.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                    serialization.NoEncryption()))
    os.chmod(k, 0o600)
    return c, k


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("pki")
    out: dict[str, Path] = {}
    for ca_name, members in (("ca", ("cluster", "client")), ("other-ca", ("stranger",))):
        ca_key = ec.generate_private_key(ec.SECP256R1())
        ca_cert = _cert(ca_name, ca_key, ca_name, ca_key, ca=True)
        out[ca_name] = d / f"{ca_name}.pem"
        out[ca_name].write_bytes(ca_cert.public_bytes(serialization.Encoding.PEM))
        for m in members:
            key = ec.generate_private_key(ec.SECP256R1())
            out[m], out[m + "-key"] = _write(d, m, _cert(m, key, ca_name, ca_key, ca=False), key)
    return out


@pytest.fixture(scope="module")
def tls_cluster(pki):
    sec = Security(tls_ca_file=str(pki["ca"]), tls_scheduler_cert=str(pki["cluster"]),
                   tls_scheduler_key=str(pki["cluster-key"]), tls_worker_cert=str(pki["cluster"]),
                   tls_worker_key=str(pki["cluster-key"]), tls_client_cert=str(pki["client"]),
                   tls_client_key=str(pki["client-key"]), require_encryption=True)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, protocol="tls://", security=sec,
                      host="127.0.0.1", dashboard_address=None) as cluster:
        yield cluster


async def _handshake(addr: str, ctx: ssl.SSLContext) -> None:
    """Open a Dask comm to the scheduler and ask it for its identity (needs the TLS handshake and the scheduler
    to answer)."""
    comm = await connect(addr, timeout=5, ssl_context=ctx)
    try:
        await comm.write({"op": "identity"})
        assert (await comm.read())["type"] == "Scheduler"
    finally:
        await comm.close()


def test_a_plain_tcp_scheduler_runs_anyones_code():
    """The attack: with no TLS, a client that knows only the address runs a function of its own on a worker."""
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster, Client(cluster.scheduler_address, timeout=10) as anyone:
        assert cluster.scheduler_address.startswith("tcp://")
        assert anyone.submit(os.getpid).result(timeout=30) != os.getpid()  # it ran in the worker's process


def test_on_a_tls_scheduler_a_client_without_the_clusters_certificate_is_refused(tls_cluster, pki):
    addr = tls_cluster.scheduler_address
    assert addr.startswith("tls://")
    # a stranger's certificate (another CA) is refused by the scheduler, naming the address
    stranger = TlsFiles(pki["other-ca"], pki["stranger"], pki["stranger-key"])
    with pytest.raises(ConfigError, match=f"--scheduler {addr}: cannot connect"):
        Engine(scheduler=addr, tls=stranger).__enter__()
    # no client certificate at all (TLS that trusts the cluster's CA, but shows nothing): refused as well
    ctx = ssl.create_default_context(cafile=str(pki["ca"]))
    ctx.check_hostname = False
    with pytest.raises(OSError):
        asyncio.run(_handshake(addr, ctx))
    # the same connection with the client's certificate gets in: what refused the one above was the certificate
    ctx.load_cert_chain(str(pki["client"]), str(pki["client-key"]))
    asyncio.run(_handshake(addr, ctx))
    # the sweep command will not even try a tls:// scheduler without the three files
    with pytest.raises(ConfigError, match="needs --tls-ca, --tls-cert and --tls-key"):
        Engine(scheduler=addr)


def test_a_sweep_on_a_tls_scheduler_with_the_clients_certificate(tls_cluster, pki, tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC)
    res = run_sweep(load_spec(spec), tmp_path / "sweep", scheduler=tls_cluster.scheduler_address,
                    tls=TlsFiles(pki["ca"], pki["client"], pki["client-key"]), progress=False)
    assert res.failed == 0 and res.table.num_rows == 2
    assert res.table.column("sim_time_s").to_pylist() == [0.3, 0.3]


def test_tls_files_are_checked_by_name_before_anything_runs(pki, tmp_path):
    key = tmp_path / "open.key"
    key.write_bytes(pki["client-key"].read_bytes())
    os.chmod(key, 0o644)
    cases = [(TlsFiles(tmp_path / "none.pem", pki["client"], pki["client-key"]), r"--tls-ca '.*none.pem'"),
             (TlsFiles(pki["ca"], pki["client"], key), r"--tls-key '.*open.key' is open to group or others"),
             (TlsFiles(pki["ca"], tmp_path / "spec.toml", pki["client-key"]), r"--tls-cert")]
    (tmp_path / "spec.toml").write_text(SPEC)
    for files, pattern in cases:
        with pytest.raises(ConfigError, match=pattern):
            run_sweep(load_spec(tmp_path / "spec.toml"), tmp_path / "out", scheduler="tls://127.0.0.1:1",
                      tls=files, progress=False)
        assert not (tmp_path / "out").exists()
    with pytest.raises(ConfigError, match="not the local cluster"):
        Engine(tls=TlsFiles(pki["ca"], pki["client"], pki["client-key"]))
