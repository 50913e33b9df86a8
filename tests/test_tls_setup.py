"""Setting a server or a station up: TLS files that cannot work, tokens no header can carry, flags that
contradict each other and hosts grpc cannot bind are one clear error before any wait, named; found by a
review of the online side (grpc said "cannot bind ... the port is in use" or waited 10 s for "no server
answering", and --insecure with TLS flags served TLS that checked no client)."""
from __future__ import annotations

import datetime
import re
import subprocess
import sys
import time

import pytest

from qoq.cli.main import main
from server_fixtures import InProcess, PipeLines, ReservedPort, artefacts, pki as make_pki  # noqa: F401


def _cert(tmp_path, name: str, days: float, passphrase: bytes | None = None):
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.timezone.utc)
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(days=30))
            .not_valid_after(now + datetime.timedelta(days=days)).sign(key, hashes.SHA256()))
    enc = serialization.BestAvailableEncryption(passphrase) if passphrase else serialization.NoEncryption()
    cp, kp = tmp_path / f"{name}.pem", tmp_path / f"{name}.key"
    cp.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    kp.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, enc))
    return cp, kp


@pytest.fixture
def files(tmp_path):
    pki = make_pki(tmp_path)
    garbage = tmp_path / "garbage.pem"
    garbage.write_text("not a certificate\n")
    return {**pki, "garbage": garbage, "expired": _cert(tmp_path, "expired", -1),
            "encrypted": _cert(tmp_path, "locked", 1, b"secret")}


def test_tls_files_are_judged_naming_the_file_and_why(files):
    from qoq.proto.tlsfiles import certificates_problem, key_pair_problem

    (srv, srv_key), (cli, cli_key) = files["server"], files["client"]
    assert key_pair_problem(srv, srv_key, "--tls-cert", "--tls-key") is None
    assert certificates_problem(files["ca"], "--tls-root") is None
    cases = [((srv, cli_key), f"--tls-key {cli_key} is not the key of --tls-cert {srv}"),
             ((files["garbage"], srv_key), f"--tls-cert {files['garbage']}: no PEM certificate"),
             ((srv, files["garbage"]), f"--tls-key {files['garbage']}: no PEM private key"),
             ((srv_key, srv), f"--tls-cert {srv_key}: no PEM certificate"),  # (the two swapped)
             (files["encrypted"], "is encrypted (a passphrase)"),
             (files["expired"], f"--tls-cert {files['expired'][0]} expired on 20")]
    for (cert, key), says in cases:
        assert says in (key_pair_problem(cert, key, "--tls-cert", "--tls-key") or "")
    assert "no PEM certificate" in certificates_problem(files["garbage"], "--tls-root")
    assert "cannot read it" in certificates_problem(files["ca"].parent / "gone.pem", "--tls-root")


def test_serve_refuses_bad_tls_files_and_insecure_with_tls_before_loading_anything(artefacts, files, tmp_path,
                                                                                    capsys):
    (srv, srv_key), (_, cli_key) = files["server"], files["client"]
    tokens = tmp_path / "tokens"
    tokens.write_text("station_a tok-a\n")
    base = ["serve", "--index", str(artefacts.index), "--store", str(tmp_path / "store"), "--port", "0"]
    cases = [(["--tls-cert", str(srv), "--tls-key", str(cli_key), "--tokens", str(tokens)], "is not the key of"),
             (["--tls-cert", str(files["expired"][0]), "--tls-key", str(files["expired"][1]), "--tokens", str(tokens)],
              "expired on"),
             (["--tls-cert", str(srv), "--tls-key", str(files["encrypted"][1]), "--tokens", str(tokens)],
              "is encrypted"),
             (["--tls-cert", str(srv), "--tls-key", str(srv_key), "--tls-client-ca", str(files["garbage"])],
              f"--tls-client-ca {files['garbage']}: no PEM certificate"),
             (["--tls-cert", str(srv), "--tls-key", str(srv_key), "--insecure"],  # (it checked no client at all)
              "--insecure means plaintext: it does not go with --tls-cert/--tls-key")]
    for extra, says in cases:
        assert main(base + extra) == 2
        err = capsys.readouterr().err
        assert says in err and "port is in use" not in err, err
        assert not (tmp_path / "store").exists()  # (before the store is made and the index loaded)
    soon = _cert(tmp_path, "soon", 2)  # (pki's certificates expire in a day: noted the same way)
    assert main(base + ["--tls-cert", str(soon[0]), "--tls-key", str(soon[1]), "--tokens", str(tokens),
                        "--index", str(tmp_path / "no_index")]) == 2
    err = capsys.readouterr().err
    assert f"note: --tls-cert {soon[0]} expires in 1.9 days" in err or "expires in 2.0 days" in err, err
    with pytest.raises(SystemExit) as e:
        main(base + ["--host", " ", "--insecure"])
    assert e.value.code == 2 and "want a host name or address" in capsys.readouterr().err


def test_ipv6_hosts_are_bracketed_and_a_failed_bind_leaves_no_new_store(artefacts, tmp_path):
    import socket

    from qoq.cli.argtypes import host

    assert host("::") == "[::]" and host("::1") == "[::1]" and host("[::1]") == "[::1]" and host("0.0.0.0") == "0.0.0.0"
    with socket.create_server(("127.0.0.1", 0)) as taken:
        r = subprocess.run([sys.executable, "-m", "qoq.cli", "serve", "--index", str(artefacts.index), "--store",
                            str(tmp_path / "new"), "--port", str(taken.getsockname()[1]), "--insecure"],
                           capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "cannot bind" in r.stderr and "the port is in use" in r.stderr, r.stderr[-2000:]
    assert not (tmp_path / "new").exists()  # (it was left behind, a valid empty store)


def test_a_station_is_told_of_bad_tls_files_and_tokens_at_once(files, capsys):
    from qoq.client import connect

    (cli, cli_key), (_, srv_key) = files["client"], files["server"]
    t0 = time.monotonic()
    cases = [({"root_cert": files["garbage"]}, "root certificate (--tls-root)"),
             ({"root_cert": srv_key.read_bytes()}, "(the bytes given) no PEM certificate"),  # (waited: a review)
             ({"root_cert": files["ca"], "client_cert": cli, "client_key": srv_key}, "is not the key of client"),
             ({"root_cert": files["ca"], "client_cert": files["expired"][0], "client_key": files["expired"][1]},
              "expired on"),
             ({"root_cert": files["ca"], "client_cert": cli.read_bytes(), "client_key": srv_key.read_bytes()},
              "client key (--tls-key) (the bytes given) is not the key of client"),  # (bytes: unchecked, then waited)
             ({"root_cert": files["ca"], "client_cert": cli, "client_key": b"not a key"},
              "client key (--tls-key) (the bytes given) no PEM private key"),
             ({"token": "tökC"}, "other than printable ASCII"),  # (grpc failed every call: INTERNAL)
             ({"token": "two words"}, "whitespace or control")]
    for kw, says in cases:
        with pytest.raises(ValueError, match=says.replace("(", r"\(").replace(")", r"\)")):
            connect("127.0.0.1:1", **kw)  # (nobody there: it used to wait 10 s for "no server answering")
    assert main(["top", "--server", "127.0.0.1:1", "--tls-root", str(files["garbage"])]) == 2
    assert f"--tls-root) {files['garbage']}: no PEM certificate" in capsys.readouterr().err
    assert main(["top", "--server", "127.0.0.1:1", "--token", "tökC"]) == 2  # (a traceback)
    assert "printable ASCII" in capsys.readouterr().err
    assert time.monotonic() - t0 < 5
    from qoq.client.api import channel_settings

    assert channel_settings(files["ca"].read_bytes(), None, None, None, 1 << 20)[1] is not None  # PEM bytes pass
    assert channel_settings(files["ca"].read_bytes(), cli.read_bytes(), cli_key.read_bytes(), None, 1 << 20)[1]
    bundle = "subject=O = Société Générale\n".encode() + files["ca"].read_bytes()  # (a TypeError: the review)
    assert channel_settings(bundle, None, None, None, 1 << 20)[1] is not None


def test_a_tokens_file_refuses_tokens_no_header_can_carry(tmp_path):
    from qoq.indexer.errors import InvalidInput
    from qoq.server.auth import load_tokens

    f = tmp_path / "tokens"
    f.write_text("st1 tokA\nst3 t\u00f6kC\n", encoding="utf-8")  # (accepted, then never usable)
    with pytest.raises(InvalidInput, match=r"tokens:2: the token of 'st3' must be printable ASCII"):
        load_tokens(f)
    f.write_text("st1 tokA # the lab's station\n")
    with pytest.raises(InvalidInput, match=r"a '#' comment takes a whole line"):
        load_tokens(f)
    f.write_text("# the lab's station\nst1 tokA\n")
    assert load_tokens(f) == {"tokA": "st1"}


def test_a_watch_waits_for_a_server_not_up_yet(artefacts, tmp_path):
    """``qoq top --watch`` outlived a server restart but gave up on a server not started yet."""
    from server_fixtures import ReservedPort

    held = ReservedPort()  # (until the server binds it)
    port = held.port
    top = subprocess.Popen([sys.executable, "-m", "qoq.cli", "top", "--server", f"127.0.0.1:{port}", "--watch", "0.5"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err = PipeLines(top.stderr)
    try:
        assert err.wait_for("retrying in 0.5 s", count=2), err.lines  # (before the server is up; not just started)
        assert top.poll() is None  # (it exited 2 after 10 s: "no QoQ server answering")
        held.release()
        s = InProcess(artefacts.index, tmp_path / "store", port=port)
        try:
            line = ""
            deadline = time.monotonic() + 60
            while "trajectories, budget" not in line and time.monotonic() < deadline:
                line = top.stdout.readline()
            assert "0 trajectories, budget" in line
        finally:
            s.close()
    finally:
        held.release()
        top.kill()
        top.wait(30)
        top.stdout.close()
        err = err.text()
    assert err.count("without TLS: is it up") == 1  # why, once (it said only UNAVAILABLE, forever)


def test_a_watch_stops_at_a_tls_refusal_naming_it(artefacts, tmp_path):
    """``qoq top --watch`` retried a certificate its --tls-root does not sign, another --server-name and TLS to a
    plaintext server for ever ("retrying in ..."): no retry mends a refusal of the handshake."""
    pki = make_pki(tmp_path)
    s = InProcess(artefacts.index, tmp_path / "store", insecure=False, tls_cert=str(pki["server"][0]),
                  tls_key=str(pki["server"][1]), tokens=str(_tokens(tmp_path)), client_token="tok-a",
                  client_kw={"root_cert": pki["ca"], "server_name": "localhost"})
    plain = InProcess(artefacts.index, tmp_path / "plain_store")
    try:
        for addr, root, name, says in ((s.addr, pki["rogue"][0], "localhost", "CERTIFICATE_VERIFY_FAILED"),
                                       (s.addr, pki["ca"], "other", "Hostname Verification"),
                                       (plain.addr, pki["ca"], "localhost", "WRONG_VERSION_NUMBER")):
            r = subprocess.run([sys.executable, "-m", "qoq.cli", "top", "--server", addr, "--tls-root", str(root),
                                "--server-name", name, "--token", "tok-a", "--watch", "0.2"],
                               capture_output=True, text=True, timeout=60)
            assert r.returncode == 2 and says in r.stderr and "over TLS: is it up" in r.stderr, r.stderr[-1500:]
            assert "retrying" not in r.stderr
        ok = subprocess.run([sys.executable, "-m", "qoq.cli", "top", "--server", s.addr, "--tls-root", str(pki["ca"]),
                             "--server-name", "localhost", "--token", "tok-a"], capture_output=True, text=True, timeout=60)
        assert ok.returncode == 0 and "0 trajectories, budget" in ok.stdout, ok.stderr[-1500:]
    finally:
        s.close()
        plain.close()


def test_a_server_that_closes_every_connection_is_named(artefacts, tmp_path):
    """A mutual-TLS server reached without a client certificate, or reached in plaintext, closes each connection
    ("Socket closed"): ``qoq top --watch`` retried it for ever without a word on why, and connect()'s wait said
    only "no QoQ server answering" (a user walkthrough). A watch goes on retrying (through a tunnel, a server
    that is down reads the same) but says what the streak may mean; a plain connect quotes grpc's last error."""
    from qoq.client import connect

    pki = make_pki(tmp_path)
    s = InProcess(artefacts.index, tmp_path / "store", insecure=False, tls_cert=str(pki["server"][0]),
                  tls_key=str(pki["server"][1]), tls_client_ca=str(pki["ca"]), tokens=str(_tokens(tmp_path)),
                  client_token="tok-a", client_kw={"root_cert": pki["ca"], "server_name": "localhost",
                                                   "wait_ready": None})
    try:
        for tls in (["--tls-root", str(pki["ca"]), "--server-name", "localhost"], []):
            top = subprocess.Popen([sys.executable, "-m", "qoq.cli", "top", "--server", s.addr, "--token", "tok-a",
                                    "--watch", "0.2", *tls], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                   text=True)
            err = PipeLines(top.stderr)
            try:
                assert err.wait_for("every connection for 5 s was closed before an answer", timeout=60), err.lines
            finally:
                top.kill()
                top.wait(30)
            said = "".join(err.lines)
            assert "Socket closed" in said and ("client certificates" if tls else "without TLS") in said, said
        with pytest.raises(ConnectionError, match="within 2.*Socket closed.*Does it require client certificates"):
            connect(s.addr, "tok-a", root_cert=pki["ca"], server_name="localhost", wait_ready=2)
    finally:
        s.close()
    with ReservedPort() as port:  # nothing listens: the wait says so
        with pytest.raises(ConnectionError, match="within 1.*Connection refused"):
            connect(f"127.0.0.1:{port}", wait_ready=1.5)


def test_a_server_address_is_host_and_port(capsys):
    """A URL, a missing port (grpc took 443) and a port out of range were waited on for 10 s."""
    import argparse

    from qoq.cli.argtypes import server_address

    for ok in ("localhost:50051", "127.0.0.1:1", "[::1]:50051", "unix:/run/qoq.sock", "dns:///qoq.example:443"):
        assert server_address(ok) == ok
    for bad, says in (("http://127.0.0.1:50051", "without its scheme (127.0.0.1:50051;"),
                      ("https://qoq.example/", "without its scheme (qoq.example:PORT;"), ("localhost", "want HOST:PORT"),
                      ("127.0.0.1:99999", "in 1..65535"), ("::1:50051", "want HOST:PORT"), ("h:0", "in 1..65535")):
        with pytest.raises(argparse.ArgumentTypeError, match=re.escape(says)):
            server_address(bad)
    from qoq.cli.main import main

    with pytest.raises(SystemExit) as e:
        main(["top", "--server", "localhost"])
    assert e.value.code == 2 and "argument --server: want HOST:PORT" in capsys.readouterr().err


def _tokens(tmp_path):
    f = tmp_path / "tokens"
    f.write_text("station_a tok-a\n")
    return f


def _signed(tmp_path, name: str, key):
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ed448
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.timezone.utc)
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(days=1))
            .not_valid_after(now + datetime.timedelta(days=30))
            .sign(key, None if isinstance(key, ed448.Ed448PrivateKey) else hashes.SHA256()))
    cp, kp = tmp_path / f"{name}.pem", tmp_path / f"{name}.key"
    cp.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    kp.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                     serialization.NoEncryption()))
    return cp, kp


def test_the_checks_refuse_no_pair_grpc_takes_and_a_bind_failure_keeps_the_tls_cause(artefacts, tmp_path, capsys):
    """Python's ssl (security level 2) refused an RSA-1024 key grpc binds with; an EC key of an RSA certificate
    was 'no PEM private key'; a pair only grpc refuses (Ed448) was reported as 'the host is not an address'."""
    from cryptography.hazmat.primitives.asymmetric import ec, ed448, rsa

    from qoq.proto.tlsfiles import key_pair_problem

    rsa1024 = _signed(tmp_path, "rsa1024", rsa.generate_private_key(65537, 1024))
    assert key_pair_problem(*rsa1024, "--tls-cert", "--tls-key") is None
    _, ec_key = _signed(tmp_path, "ec", ec.generate_private_key(ec.SECP256R1()))
    assert "is not the key of --tls-cert" in key_pair_problem(rsa1024[0], ec_key, "--tls-cert", "--tls-key")
    tokens = tmp_path / "tokens"
    tokens.write_text("station_a tok-a\n")
    cert, key = _signed(tmp_path, "ed448", ed448.Ed448PrivateKey.generate())
    assert main(["serve", "--index", str(artefacts.index), "--store", str(tmp_path / "store"), "--port", "0",
                 "--tls-cert", str(cert), "--tls-key", str(key), "--tokens", str(tokens), "--no-aio",
                 "--featurizer-process", "off"]) == 2
    err = capsys.readouterr().err
    assert "cannot bind" in err and "grpc refused the TLS certificate/key" in err, err
