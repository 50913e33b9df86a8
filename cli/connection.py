"""What the client commands (``qoq stream``, ``qoq top``, ``qoq discard``) share: the flags that reach a server,
and the connection they make. Imports no torch."""
from __future__ import annotations

import argparse
import os

# grpc's own INFO lines (a failed TLS handshake: ten "Handshake failed" lines per connect) bury the one-line
# error these commands print; GRPC_VERBOSITY=INFO (or DEBUG) in the environment brings them back
os.environ.setdefault("GRPC_VERBOSITY", "ERROR")

from .argtypes import server_address  # noqa: E402


def client_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--server", required=True, type=server_address,
                   help="HOST:PORT, as qoq serve's 'listening on' line names it (or a grpc target: unix:PATH)")
    p.add_argument("--token", default=os.environ.get("QOQ_TOKEN"), help="bearer token (default $QOQ_TOKEN)")
    p.add_argument("--tls-root", help="CA/server certificate to verify the server (enables TLS; with only "
                   "--tls-cert/--tls-key the system CAs verify it)")
    p.add_argument("--tls-cert", help="client certificate (mutual TLS)")
    p.add_argument("--tls-key", help="client key (mutual TLS)")
    p.add_argument("--server-name", help="TLS name to expect (overrides the host in --server)")


def connect(a: argparse.Namespace, wait_ready: float | None = 10.0, station: str | None = None):
    """A :class:`qoq.client.Client` from the flags of :func:`client_args`; a bad token or TLS file is bad input.
    ``station``: the name the caller gives itself (``qoq-station`` metadata)."""
    from qoq.client import connect as open_client
    from qoq.indexer.errors import InvalidInput

    if bool(a.tls_cert) != bool(a.tls_key):
        raise InvalidInput("--tls-cert and --tls-key go together (mutual TLS)")
    try:
        return open_client(a.server, a.token, a.tls_root, a.tls_cert, a.tls_key, a.server_name, wait_ready=wait_ready,
                           station=station)
    except ValueError as e:  # (a traceback)
        raise InvalidInput(str(e)) from None
