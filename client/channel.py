"""gRPC channels to a recede server: plaintext or TLS, with or without a bearer token.

A server started with ``--token-file`` (or ``$RECEDE_TOKEN``) wants the metadata
``authorization: Bearer <token>`` on every call but the health service's; one started with
``--tls-cert``/``--tls-key`` speaks TLS only, and with ``--tls-client-ca`` wants a client
certificate too. :func:`open_channel` builds the matching channel.

The token travels as per-call metadata added by a client interceptor rather than as gRPC call
credentials, because gRPC refuses call credentials on a plaintext channel, and a token over
plaintext is legitimate on loopback (the server refuses plaintext beyond loopback by itself).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import grpc

from recede.protocol.secrets import read_secret

#: Where the command-line clients read a token from when no ``--token-file`` is given (the same
#: variable ``recede serve`` reads).
TOKEN_ENV = "RECEDE_TOKEN"

#: PEM bytes, or the path of a PEM file.
Pem = bytes | str | os.PathLike


def _pem(what: str, value: Pem | None) -> bytes | None:
    if value is None or isinstance(value, bytes):
        return value
    try:
        return Path(value).read_bytes()
    except OSError as e:
        raise ValueError(f"{what}: cannot read {value}: {e.strerror}") from None


def without_fork_handlers() -> None:
    """Turns gRPC's fork handlers off for this process, unless the user chose otherwise.

    With a channel open, gRPC's handlers (grpcio 1.80 to at least 1.86) can crash a child that
    ``subprocess`` forks before it executes (grpc/grpc#43055): ``recede demo --server --video``
    lost its ffmpeg 2 runs in 10 under load. recede never forks a process that uses gRPC, so it
    needs none of them. gRPC reads ``GRPC_ENABLE_FORK_SUPPORT`` when it first starts, at the
    first channel or server; an explicit value in the environment is kept.
    """
    os.environ.setdefault("GRPC_ENABLE_FORK_SUPPORT", "false")


def read_token(path: str | os.PathLike | None = None) -> str | None:
    """A token from a file (stripped), else from ``$RECEDE_TOKEN``, else None.

    Raises:
        ValueError: the file cannot be read or holds an empty token.
    """
    return read_secret(path, "--token-file", TOKEN_ENV)


class _BearerToken(grpc.UnaryUnaryClientInterceptor, grpc.UnaryStreamClientInterceptor,
                   grpc.StreamUnaryClientInterceptor, grpc.StreamStreamClientInterceptor):
    """Adds ``authorization: Bearer <token>`` to every call's metadata."""

    def __init__(self, token: str):
        self._header = ("authorization", f"Bearer {token}")

    def _with_token(self, details: grpc.ClientCallDetails) -> grpc.ClientCallDetails:
        metadata = [*(details.metadata or ()), self._header]
        return _CallDetails(details.method, details.timeout, metadata, details.credentials,
                            details.wait_for_ready, details.compression)

    def intercept_unary_unary(self, continuation, client_call_details, request):
        return continuation(self._with_token(client_call_details), request)

    def intercept_unary_stream(self, continuation, client_call_details, request):
        return continuation(self._with_token(client_call_details), request)

    def intercept_stream_unary(self, continuation, client_call_details, request_iterator):
        return continuation(self._with_token(client_call_details), request_iterator)

    def intercept_stream_stream(self, continuation, client_call_details, request_iterator):
        return continuation(self._with_token(client_call_details), request_iterator)


class _CallDetails(grpc.ClientCallDetails):
    def __init__(self, method, timeout, metadata, credentials, wait_for_ready, compression):
        self.method, self.timeout, self.metadata = method, timeout, metadata
        self.credentials, self.wait_for_ready = credentials, wait_for_ready
        self.compression = compression


def open_channel(address: str, *, token: str | None = None,
                 root_certificates: Pem | None = None, tls: bool | None = None,
                 private_key: Pem | None = None, certificate_chain: Pem | None = None,
                 options: Sequence[tuple[str, object]] = ()) -> grpc.Channel:
    """A channel to ``address`` (``host:port``).

    Args:
        address: the server.
        token: the bearer token to send on every call (None: none).
        root_certificates: CA certificates (PEM bytes or a file) that signed the server's
            certificate; giving them turns TLS on.
        tls: force TLS on (with the system's CAs when ``root_certificates`` is None) or off;
            default: on when any certificate argument is given.
        private_key: the client's key (PEM bytes or a file), for servers that want mutual TLS.
        certificate_chain: the client's certificate (PEM bytes or a file), with ``private_key``.
        options: more gRPC channel options.

    Raises:
        ValueError: a certificate file cannot be read, or only one of ``private_key`` and
            ``certificate_chain`` is given, or certificates with ``tls=False``.
    """
    if (private_key is None) != (certificate_chain is None):
        raise ValueError("a client certificate needs both private_key and certificate_chain")
    without_fork_handlers()
    given = any(v is not None for v in (root_certificates, private_key, certificate_chain))
    if tls is False and given:
        raise ValueError("certificates were given with tls=False")
    if tls or (tls is None and given):
        credentials = grpc.ssl_channel_credentials(
            root_certificates=_pem("root_certificates", root_certificates),
            private_key=_pem("private_key", private_key),
            certificate_chain=_pem("certificate_chain", certificate_chain))
        channel = grpc.secure_channel(address, credentials, options=list(options))
    else:
        channel = grpc.insecure_channel(address, options=list(options))
    if token is not None:
        channel = grpc.intercept_channel(channel, _BearerToken(token))
    return channel
