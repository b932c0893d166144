"""How to reach the server: the target, TLS credentials, the API key and channel options."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Optional, Union

import grpc

from .errors import InvalidArgument

#: A PEM file: its path, or its bytes.
Pem = Union[str, "os.PathLike[str]", bytes]

#: Largest message sent or accepted (a 36 x 2048 panorama is 295 KB).
MAX_MESSAGE_BYTES = 64 * 1024 * 1024

#: The header that carries the episode id, so proxies can route a whole episode to one replica.
EPISODE_ID_HEADER = "x-episode-id"


def _read_pem(name: str, pem: Pem) -> bytes:
    if isinstance(pem, bytes):
        return pem
    try:
        with open(pem, "rb") as f:
            return f.read()
    except OSError as e:
        raise InvalidArgument(f"{name}: cannot read {os.fspath(pem)!r}: {e.strerror}") from None


@dataclass(frozen=True)
class Connection:
    """A parsed target with its credentials: what both the sync and the asyncio clients open."""

    address: str
    credentials: Optional[grpc.ChannelCredentials]
    options: tuple[tuple[str, Union[int, str]], ...]
    api_key: Optional[str]

    @classmethod
    def parse(
        cls,
        target: str,
        *,
        tls_ca: Optional[Pem],
        tls_cert: Optional[Pem],
        tls_key: Optional[Pem],
        tls_domain: Optional[str],
        api_key: Optional[str],
    ) -> Connection:
        """Checks the target and credentials fit together; TLS for ``https://`` or `tls_ca`."""
        if not isinstance(target, str) or not target.strip():
            raise InvalidArgument(f"target: expected HOST:PORT, http://HOST:PORT or https://HOST:PORT, got {target!r}")
        target = target.strip()
        https = target.startswith("https://")
        if target.startswith("http://"):
            if tls_ca is not None:
                raise InvalidArgument(f"tls_ca: set for the plaintext target {target}; use https://HOST:PORT")
            address = target[len("http://") :]
        elif https:
            address = target[len("https://") :]
        else:
            address = target
        address = address.rstrip("/")
        if not address or "/" in address:
            raise InvalidArgument(f"target: expected HOST:PORT after the scheme, got {target!r}")
        tls = https or tls_ca is not None
        if (tls_cert is None) != (tls_key is None):
            raise InvalidArgument("tls_cert and tls_key: give both (mutual TLS) or neither")
        if not tls and tls_cert is not None:
            raise InvalidArgument("tls_cert/tls_key: need TLS (an https:// target or tls_ca)")
        credentials = None
        if tls:
            credentials = grpc.ssl_channel_credentials(
                root_certificates=_read_pem("tls_ca", tls_ca) if tls_ca is not None else None,
                private_key=_read_pem("tls_key", tls_key) if tls_key is not None else None,
                certificate_chain=_read_pem("tls_cert", tls_cert) if tls_cert is not None else None,
            )
        if api_key is not None:
            key = api_key.strip()
            if not key or not all(33 <= ord(c) <= 126 for c in key):
                raise InvalidArgument("api_key: expected printable ASCII without spaces")
            api_key = key
        options: list[tuple[str, Union[int, str]]] = [
            ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
            # Reconnect to a restarted replica at the pace of the client's own retries (grpc's
            # default waits 1 s and more between connection attempts).
            ("grpc.initial_reconnect_backoff_ms", 100),
            ("grpc.min_reconnect_backoff_ms", 100),
            ("grpc.max_reconnect_backoff_ms", 2000),
            # The client retries by itself, with step numbers (grvln._retry); grpc's own retry
            # machinery would only buffer every request for nothing (about 10% of the
            # client's CPU per call, measured).
            ("grpc.enable_retries", 0),
        ]
        if tls_domain:
            options.append(("grpc.ssl_target_name_override", tls_domain))
        return cls(address, credentials, tuple(options), api_key)

    def metadata(self, episode_id: str = "") -> tuple[tuple[str, str], ...]:
        """The call's metadata: the API key and the episode id header."""
        md: list[tuple[str, str]] = []
        if self.api_key is not None:
            md.append(("authorization", f"Bearer {self.api_key}"))
        if episode_id:
            md.append((EPISODE_ID_HEADER, episode_id))
        return tuple(md)
