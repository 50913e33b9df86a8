"""The PEM files both ends hand to grpc, checked first with the standard library's ``ssl`` (both the
server and a station may use it: it imports nothing of ours). grpc says nothing useful about a bad file:
the server reported "cannot bind ... the port is in use", a station waited 10 s for "no server answering",
and a passphrase-protected key or a key of another certificate looked the same as a server that is down."""
from __future__ import annotations

import os
import ssl
import tempfile
import time
from pathlib import Path


def _refuse_passphrase() -> bytes:
    raise _Encrypted


class _Encrypted(Exception):
    pass


def _context() -> ssl.SSLContext:
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    ctx.set_ciphers("DEFAULT:@SECLEVEL=0")  # (Python's level 2 refused RSA-1024 keys that grpc takes)
    return ctx


def certificates_problem(path: str | Path | bytes, label: str) -> str | None:
    """Why ``path`` (or PEM ``bytes``) holds no PEM certificate (a CA to trust, or an end's own
    certificate), or None."""
    try:
        if isinstance(path, bytes):  # (text outside the PEM blocks may be any: "subject=O = Société ...")
            _context().load_verify_locations(cadata=path.decode("ascii", errors="ignore"))
        else:
            _context().load_verify_locations(cafile=str(path))
    except (ssl.SSLError, ValueError, TypeError):
        where = "(the bytes given)" if isinstance(path, bytes) else f"{path}:"
        return f"{label} {where} no PEM certificate in it (-----BEGIN CERTIFICATE-----)"
    except OSError as e:
        return f"{label} {path}: cannot read it ({e.strerror or e})"
    return None


def key_pair_problem(cert: str | Path | bytes, key: str | Path | bytes, cert_label: str, key_label: str,
                     now: float | None = None) -> str | None:
    """Why ``cert`` and ``key`` (paths or PEM ``bytes``) are no usable pair (unreadable, encrypted,
    another certificate's key, expired), or None; the labels name them (``--tls-cert``, ``client key``)."""
    if isinstance(cert, bytes) or isinstance(key, bytes):  # (ssl loads a key pair from files only: a
        with tempfile.TemporaryDirectory(prefix="qoq-tls-") as d:  # private folder, gone at once)
            files = []
            for name, v in (("cert.pem", cert), ("key.pem", key)):
                if isinstance(v, bytes):
                    f = Path(d) / name
                    fd = os.open(f, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
                    with os.fdopen(fd, "wb") as out:
                        out.write(v)
                    files.append(f)
                else:
                    files.append(Path(v))
            bad = key_pair_problem(files[0], files[1], cert_label, key_label, now)
        for v, f in ((cert, files[0]), (key, files[1])):
            if bad and isinstance(v, bytes):
                bad = bad.replace(f"{f}:", "(the bytes given)").replace(str(f), "(the bytes given)")
        return bad
    bad = certificates_problem(cert, cert_label)
    if bad:
        return bad
    try:
        _context().load_cert_chain(str(cert), str(key), password=_refuse_passphrase)
    except _Encrypted:
        return (f"{key_label} {key} is encrypted (a passphrase): grpc takes unencrypted keys only "
                f"(openssl pkey -in {key} -out plain.key)")
    except ssl.SSLError as e:
        if "KEY_VALUES_MISMATCH" in str(e) or "NO_CERTIFICATE_ASSIGNED" in str(e):  # (an EC key of an RSA cert)
            return f"{key_label} {key} is not the key of {cert_label} {cert}"
        if "PEM lib" in str(e) or "NO_START_LINE" in str(e):
            return f"{key_label} {key}: no PEM private key in it (-----BEGIN ... PRIVATE KEY-----)"
        return None  # (another judgement of OpenSSL's: grpc's own may differ, let it decide)
    except OSError as e:
        return f"{key_label} {key}: cannot read it ({e.strerror or e})"
    expires = not_after(cert)
    if expires is not None and expires < (time.time() if now is None else now):
        return f"{cert_label} {cert} expired on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime(expires))}"
    return None


def not_after(cert: str | Path) -> float | None:
    """When the first certificate of ``cert`` expires (Unix time); None where the stdlib cannot tell."""
    try:
        decoded = ssl._ssl._test_decode_cert(str(cert))  # type: ignore[attr-defined]  # (CPython's, private)
        return float(ssl.cert_time_to_seconds(decoded["notAfter"]))
    except Exception:  # noqa: BLE001 -- no expiry check rather than a false refusal
        return None
