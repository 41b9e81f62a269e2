"""Bearer tokens for ``dmg-server --tokens FILE``: the token file, a helper that issues tokens,
and the server interceptor that checks them.

The token file holds one token per line, hashed, with the name of whoever holds it::

    # dmg-server tokens: sha256 of the token, then its holder's name
    sha256:5f0c...e1 alice-maya
    sha256:9ab2...07 render-farm

Tokens are 32 random bytes (``secrets.token_urlsafe``), so a plain SHA-256 is enough: a
slow salted hash (scrypt, PBKDF2) defends guessable passwords, not 256-bit random strings,
and would cost every call milliseconds. Only hashes are stored; a token is printed once
when it is issued (``dmg-server tokens add NAME --tokens FILE``, or
``python -m dmg_server.auth add NAME --tokens FILE``) and never again.

Clients send ``authorization: Bearer TOKEN``. :class:`TokenInterceptor` answers a call
without the header UNAUTHENTICATED and one whose token is not in the file PERMISSION_DENIED;
the comparison runs over every stored hash with :func:`hmac.compare_digest`, so its time
does not depend on which hash (or how much of one) matched. The health service stays open
(probes carry no token); reflection follows the same rule as ``dmg.v1.DmgService``. The file
is read again when it changes (checked at most every ``RELOAD_CHECK_S``), so a token added or
revoked takes effect without a restart (a Kubernetes secret update lands the same way).

:func:`caller` gives the name behind the current call (for per-call logs), "" when the server
runs without tokens.
"""

from __future__ import annotations

import argparse
import contextvars
import hashlib
import hmac
import logging
import os
import re
import secrets
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc

from dmg.io.atomic import atomic_write

log = logging.getLogger(__name__)

#: Methods under these prefixes need no token (Kubernetes' gRPC probe sends none).
OPEN_PREFIXES = ("/grpc.health.v1.Health/",)
SCHEME = "sha256"
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._@+-]{0,63}$")
TOKEN_BYTES = 32
RELOAD_CHECK_S = 2.0  # the token file's mtime is looked at no more often than this

_caller: contextvars.ContextVar[str] = contextvars.ContextVar("dmg_caller", default="")


def caller() -> str:
    """The token name of the call this thread serves ("" without ``--tokens``). grpcio runs
    the interceptor and the handler in one per-call ``contextvars`` context."""
    return _caller.get()


class TokenFileError(ValueError):
    """The token file cannot be used; the message names the file and the line."""


def hash_token(token: str) -> str:
    """The stored form of ``token``: ``sha256:<64 hex digits>``."""
    return f"{SCHEME}:{hashlib.sha256(token.encode('utf-8')).hexdigest()}"


@dataclass(frozen=True)
class TokenEntry:
    digest: bytes  # 32 bytes, SHA-256 of the token
    name: str


def parse_tokens(text: str, source: str = "tokens") -> list[TokenEntry]:
    """The entries of a token file's ``text``; a malformed line raises :class:`TokenFileError`
    naming ``source`` and the line number. Names are unique."""
    entries: list[TokenEntry] = []
    names: set[str] = set()
    for no, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 2:
            raise TokenFileError(f"{source}:{no}: expected 'sha256:HEX NAME', got {len(parts)} "
                                 "fields")
        hashed, name = parts
        scheme, _, hexd = hashed.partition(":")
        if scheme != SCHEME or not re.fullmatch(r"[0-9a-f]{64}", hexd):
            raise TokenFileError(f"{source}:{no}: the hash must be 'sha256:' and 64 lowercase "
                                 "hex digits")
        if not NAME_RE.match(name):
            raise TokenFileError(f"{source}:{no}: bad name {name[:80]!r} (letters, digits and "
                                 "._@+- only, at most 64)")
        if name in names:
            raise TokenFileError(f"{source}:{no}: name {name!r} appears twice")
        names.add(name)
        entries.append(TokenEntry(bytes.fromhex(hexd), name))
    return entries


class TokenStore:
    """The token file, read at start and again whenever it changes."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self._checked = 0.0
        self._stamp: tuple[int, int] | None = None
        self._entries: list[TokenEntry] = []
        self._load()  # a bad file at start is an error; later a bad edit keeps the old entries
        if not self._entries:
            log.warning("token file %s holds no tokens: every call will be refused", self.path)

    def _load(self) -> None:
        try:
            st = self.path.stat()
            text = self.path.read_text(encoding="utf-8")
        except OSError as e:
            raise TokenFileError(f"cannot read the token file {self.path}: {e.strerror}") from None
        self._entries = parse_tokens(text, str(self.path))
        self._stamp = (st.st_mtime_ns, st.st_size)

    def _refresh(self) -> None:
        now = time.monotonic()
        if now - self._checked < RELOAD_CHECK_S:
            return
        with self._lock:
            if now - self._checked < RELOAD_CHECK_S:
                return
            self._checked = now
            try:
                st = self.path.stat()
                if (st.st_mtime_ns, st.st_size) == self._stamp:
                    return
                before = len(self._entries)
                self._load()
                log.info("token file %s reloaded: %d token(s), was %d", self.path,
                         len(self._entries), before)
            except (OSError, TokenFileError) as e:
                log.error("token file changed but cannot be used (%s); keeping the %d token(s) "
                          "read before", e, len(self._entries))

    def __len__(self) -> int:
        return len(self._entries)

    def name_of(self, token: str) -> str | None:
        """The name holding ``token``, None if no entry matches (constant time per entry,
        every entry compared)."""
        self._refresh()
        digest = hashlib.sha256(token.encode("utf-8")).digest()
        found: str | None = None
        for e in self._entries:
            if hmac.compare_digest(digest, e.digest):
                found = e.name
        return found


def bearer(metadata: Any) -> str | None:
    """The token of an ``authorization: Bearer TOKEN`` header in ``metadata`` (pairs), None
    when there is no such header. A header of another form gives ""."""
    for key, value in metadata or ():
        if key == "authorization":
            text = value.decode("ascii", "replace") if isinstance(value, bytes) else str(value)
            scheme, _, token = text.strip().partition(" ")
            return token.strip() if scheme.lower() == "bearer" else ""
    return None


def _refusal(handler: grpc.RpcMethodHandler, code: grpc.StatusCode,
             message: str) -> grpc.RpcMethodHandler:
    """A handler of the same kind as ``handler`` that ends the call with ``code``."""

    def deny(_request: Any, context: grpc.ServicerContext) -> Any:
        context.abort(code, message)

    kw = {"request_deserializer": handler.request_deserializer,
          "response_serializer": handler.response_serializer}
    if handler.unary_unary:
        return grpc.unary_unary_rpc_method_handler(deny, **kw)
    if handler.unary_stream:
        return grpc.unary_stream_rpc_method_handler(deny, **kw)
    if handler.stream_unary:
        return grpc.stream_unary_rpc_method_handler(deny, **kw)
    return grpc.stream_stream_rpc_method_handler(deny, **kw)


class TokenInterceptor(grpc.ServerInterceptor):
    """Checks ``authorization: Bearer`` on every call outside :data:`OPEN_PREFIXES`."""

    def __init__(self, store: TokenStore) -> None:
        self.store = store

    def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], grpc.RpcMethodHandler | None],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler | None:
        method = str(handler_call_details.method)
        handler = continuation(handler_call_details)
        if handler is None or method.startswith(OPEN_PREFIXES):
            return handler
        token = bearer(handler_call_details.invocation_metadata)
        if token is None:
            return _refusal(handler, grpc.StatusCode.UNAUTHENTICATED,
                            "this server needs a token: send 'authorization: Bearer TOKEN' "
                            "(dmg --token-file FILE or DMG_TOKEN)")
        name = self.store.name_of(token) if token else None
        if name is None:
            log.warning("refused %s: unknown token", method)
            return _refusal(handler, grpc.StatusCode.PERMISSION_DENIED,
                            "the token is not known to this server")
        _caller.set(name)
        if log.isEnabledFor(logging.DEBUG):
            log.debug("call %s by %s", method, name)
            return _log_end(handler, method, name)
        return handler


def _log_end(handler: grpc.RpcMethodHandler, method: str, name: str) -> grpc.RpcMethodHandler:
    """``handler`` logging (DEBUG) when its call ends, however it ends."""
    kind = next(k for k in ("unary_unary", "unary_stream", "stream_unary", "stream_stream")
                if getattr(handler, k))
    inner = getattr(handler, kind)

    def behavior(request: Any, context: grpc.ServicerContext) -> Any:
        context.add_callback(lambda: log.debug("ended %s by %s", method, name))
        return inner(request, context)

    return handler._replace(**{kind: behavior})


# --------------------------------------------------------------------------------------------
# Issuing tokens


def add_token(path: str | os.PathLike[str], name: str) -> str:
    """Append a new token for ``name`` to the token file ``path`` (created if absent, mode
    0600) and return the token, the only time it is seen in clear."""
    if not NAME_RE.match(name):
        raise TokenFileError(f"bad name {name[:80]!r}: letters, digits and ._@+- only, at most 64")
    p = Path(path)
    old = p.read_text(encoding="utf-8") if p.exists() else (
        "# dmg-server tokens: sha256 of the token, then its holder's name\n")
    entries = parse_tokens(old, str(p))
    if any(e.name == name for e in entries):
        raise TokenFileError(f"{p}: name {name!r} already has a token (revoke it first)")
    token = secrets.token_urlsafe(TOKEN_BYTES)
    text = old if old.endswith("\n") or not old else old + "\n"
    with atomic_write(p, "w", encoding="utf-8") as f:
        f.write(f"{text}{hash_token(token)} {name}\n")
    os.chmod(p, 0o600)
    return token


def revoke_token(path: str | os.PathLike[str], name: str) -> None:
    """Remove ``name``'s token from the file."""
    p = Path(path)
    lines = p.read_text(encoding="utf-8").splitlines(keepends=True)
    parse_tokens("".join(lines), str(p))
    kept = [ln for ln in lines if ln.split()[1:2] != [name] or ln.lstrip().startswith("#")]
    if len(kept) == len(lines):
        raise TokenFileError(f"{p}: no token named {name!r}")
    with atomic_write(p, "w", encoding="utf-8") as f:
        f.write("".join(kept))
    os.chmod(p, 0o600)


def main(argv: list[str] | None = None) -> int:
    """``dmg-server tokens add|revoke|list NAME --tokens FILE``."""
    ap = argparse.ArgumentParser(
        prog="dmg-server tokens",
        description="Issue, revoke and list the bearer tokens of 'dmg-server --tokens FILE'. "
                    "'add' prints the new token once on stdout; only its hash is stored.",
    )
    ap.add_argument("action", choices=("add", "revoke", "list"))
    ap.add_argument("name", nargs="?", help="who holds the token (add, revoke)")
    ap.add_argument("--tokens", required=True, metavar="FILE", help="the token file")
    args = ap.parse_args(argv)
    try:
        if args.action == "list":
            for e in parse_tokens(Path(args.tokens).read_text(encoding="utf-8"), args.tokens):
                print(e.name)
            return 0
        if not args.name:
            ap.error(f"{args.action} needs a NAME")
        if args.action == "add":
            token = add_token(args.tokens, args.name)
            print(token)
            print(f"token for {args.name} added to {args.tokens}; it is shown only now",
                  file=sys.stderr)
        else:
            revoke_token(args.tokens, args.name)
            print(f"token of {args.name} removed from {args.tokens}", file=sys.stderr)
    except (TokenFileError, OSError) as e:
        print(f"dmg-server tokens: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
