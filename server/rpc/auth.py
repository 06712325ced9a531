"""Who may call the agent server: bearer tokens, TLS credentials, and the exposure rule.

A server started with a token answers every RPC that lacks the metadata
``authorization: Bearer <token>`` with UNAUTHENTICATED, except the gRPC health service, which
probes (Docker's HEALTHCHECK, Kubernetes) call without secrets. With a certificate and key it
speaks TLS only; with a client CA as well, only clients holding a certificate signed by that CA
get past the handshake (mutual TLS).

A token sent in clear text can be read off the wire, and TLS without a token lets anyone who can
connect drive the server; so binding beyond loopback without both is refused at startup
(:func:`check_exposure`) unless the operator says ``insecure``.
"""

from __future__ import annotations

import hmac
import ipaddress
import os
from collections.abc import Callable, Mapping
from pathlib import Path

import grpc

from recede.protocol.secrets import read_secret

#: The environment variable the server and the command-line clients read the token from when
#: no token file is given.
TOKEN_ENV = "RECEDE_TOKEN"

#: RPCs under these method prefixes need no token: the standard health service only.
OPEN_METHODS = ("/grpc.health.v1.Health/",)

_LOOPBACK_NAMES = ("localhost", "localhost.")


class InsecureExposureError(RuntimeError):
    """The server would listen beyond loopback without TLS and a token."""


def load_token(path: str | os.PathLike | None = None,
               environ: Mapping[str, str] | None = None) -> str | None:
    """The shared secret: the first line of ``path``, else ``$RECEDE_TOKEN``, else None.

    A file keeps the secret out of the process list and shell history (``docker secret`` mounts
    one); surrounding whitespace (the file's trailing newline) is not part of the token.

    Args:
        path: a file holding the token.
        environ: where to look for :data:`TOKEN_ENV` (default ``os.environ``).

    Raises:
        RuntimeError: the file cannot be read, or the token is empty or holds whitespace or
            characters that cannot travel in a gRPC header.
    """
    environ = os.environ if environ is None else environ
    if path is None and TOKEN_ENV in environ and not environ[TOKEN_ENV].strip():
        # Set but blank: a mistake, not a wish to run without a token.
        raise RuntimeError(f"${TOKEN_ENV}: the token is empty")
    try:
        token = read_secret(path, "--token-file", TOKEN_ENV, environ)
    except ValueError as e:
        raise RuntimeError(str(e)) from None
    if token is None:
        return None
    source = f"--token-file {path}" if path is not None else f"${TOKEN_ENV}"
    # Header values are printable ASCII; a token with a space or newline could never match.
    if not all(33 <= ord(c) <= 126 for c in token):
        raise RuntimeError(f"{source}: the token must be printable ASCII without spaces")
    return token


def is_loopback(host: str) -> bool:
    """Whether ``host`` names only this machine (127.0.0.0/8, ::1 or ``localhost``).

    Wildcards (``0.0.0.0``, ``::``, ``""``) and every other name count as beyond loopback: a
    name could resolve anywhere.
    """
    if host.lower() in _LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_exposure(host: str, *, tls: bool, token: bool, insecure: bool = False) -> None:
    """Refuses to listen beyond loopback without both TLS and a token (unless ``insecure``).

    Raises:
        InsecureExposureError: saying what is missing and how to add it.
    """
    if insecure or is_loopback(host) or (tls and token):
        return
    missing = " and ".join(what for what, given in (
        ("TLS (--tls-cert FILE --tls-key FILE)", tls),
        (f"a token (--token-file FILE or ${TOKEN_ENV})", token)) if not given)
    raise InsecureExposureError(
        f"refusing to listen on {host} (beyond loopback) without {missing}: anyone who can "
        "reach it could drive the server; add them, bind 127.0.0.1, or pass --insecure on a "
        "network you trust")


def _read_pem(option: str, path: str | os.PathLike, marker: str) -> bytes:
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise RuntimeError(f"{option} {path}: cannot read it: {e.strerror}") from None
    # "PRIVATE KEY-----" ends PKCS#8, EC and RSA key headers alike.
    if b"-----BEGIN " not in data or f"{marker}-----".encode() not in data:
        raise RuntimeError(f"{option} {path}: not a PEM file with a {marker.lower()}")
    return data


def server_credentials(cert_file: str | os.PathLike, key_file: str | os.PathLike,
                       client_ca_file: str | os.PathLike | None = None) -> grpc.ServerCredentials:
    """TLS credentials of the server, read from PEM files.

    Args:
        cert_file: the server's certificate chain (PEM).
        key_file: its private key (PEM).
        client_ca_file: CA certificates (PEM) that must have signed every client's
            certificate; None: clients need no certificate.

    Raises:
        RuntimeError: a file is missing, unreadable, or holds no PEM block of its kind.
    """
    cert = _read_pem("--tls-cert", cert_file, "CERTIFICATE")
    key = _read_pem("--tls-key", key_file, "PRIVATE KEY")
    ca = None
    if client_ca_file is not None:
        ca = _read_pem("--tls-client-ca", client_ca_file, "CERTIFICATE")
    return grpc.ssl_server_credentials([(key, cert)], root_certificates=ca,
                                       require_client_auth=ca is not None)


class TokenInterceptor(grpc.ServerInterceptor):
    """Lets through only calls that carry ``authorization: Bearer <token>``.

    Args:
        token: the shared secret.
        open_methods: method-name prefixes that need no token (default: the health service).
    """

    def __init__(self, token: str, open_methods: tuple[str, ...] = OPEN_METHODS):
        self._token = token.encode()
        self._open = open_methods

    def _authorized(self, metadata) -> str | None:
        """None when the call may proceed, else why not."""
        values = [v for k, v in (metadata or ()) if k == "authorization"]
        if not values:
            return "no 'authorization: Bearer <token>' metadata"
        scheme, _, presented = values[0].partition(" ")
        if scheme.lower() != "bearer":
            return "the authorization metadata must read 'Bearer <token>'"
        # Constant time: how much of a guess matched must not show in the answer's timing.
        if not hmac.compare_digest(presented.strip().encode(), self._token):
            return "invalid token"
        return None

    def intercept_service(self, continuation: Callable, handler_call_details):
        """Passes an authorized call on; answers any other with UNAUTHENTICATED."""
        if handler_call_details.method.startswith(self._open):
            return continuation(handler_call_details)
        reason = self._authorized(handler_call_details.invocation_metadata)
        if reason is None:
            return continuation(handler_call_details)
        handler = continuation(handler_call_details)
        if handler is None:  # an unknown method: let gRPC say UNIMPLEMENTED
            return None
        return _refusal(handler, reason)


def _refusal(handler: grpc.RpcMethodHandler, reason: str) -> grpc.RpcMethodHandler:
    """A handler of the same kind as ``handler`` that aborts with UNAUTHENTICATED."""

    def abort(request, context):
        context.abort(grpc.StatusCode.UNAUTHENTICATED, reason)

    codec = {"request_deserializer": handler.request_deserializer,
             "response_serializer": handler.response_serializer}
    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(abort, **codec)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(abort, **codec)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(abort, **codec)
    return grpc.unary_unary_rpc_method_handler(abort, **codec)
