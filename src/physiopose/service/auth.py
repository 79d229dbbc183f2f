"""API keys: ``ppk_<key id>_<secret>``; only an scrypt hash of the secret is stored.

The key id is public (it names the row and appears in logs and ``physiopose keys list``); the secret is 256 random
bits. Verification hashes the presented secret with the stored salt and parameters and compares in constant time
(:func:`hmac.compare_digest`). A worker remembers a verified key for ``auth_cache_s`` seconds (keyed by a keyed
hash of the whole key, never the key itself), so streams and requests do not pay for scrypt each time.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
import threading
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from physiopose.service.db import Principal, Storage

KEY_PREFIX = "ppk"
_KEY_RE = re.compile(r"^ppk_([0-9a-f]{12})_([A-Za-z0-9_-]{20,128})$")
SCRYPT_N, SCRYPT_R, SCRYPT_P, SCRYPT_DKLEN = 2**14, 8, 1, 32


def hash_secret(secret: str, salt: bytes | None = None, n: int = SCRYPT_N, r: int = SCRYPT_R, p: int = SCRYPT_P) -> str:
    salt = secrets.token_bytes(16) if salt is None else salt
    digest = hashlib.scrypt(secret.encode("utf-8"), salt=salt, n=n, r=r, p=p, dklen=SCRYPT_DKLEN, maxmem=64 * 1024 * 1024)
    return f"scrypt${n}${r}${p}${salt.hex()}${digest.hex()}"


def verify_secret(secret: str, stored: str) -> bool:
    try:
        algo, n, r, p, salt_hex, digest_hex = stored.split("$")
        if algo != "scrypt":
            return False
        expected = bytes.fromhex(digest_hex)
        digest = hashlib.scrypt(secret.encode("utf-8"), salt=bytes.fromhex(salt_hex), n=int(n), r=int(r), p=int(p),
                                dklen=len(expected), maxmem=64 * 1024 * 1024)
    except (ValueError, TypeError):
        return False
    return hmac.compare_digest(digest, expected)


_DUMMY_HASH = hash_secret("x" * 43, salt=b"\0" * 16)


def generate_key() -> tuple[str, str, str]:
    """A new key: ``(full key to give the user, key id, secret)``."""
    key_id = secrets.token_hex(6)
    secret = secrets.token_urlsafe(32)
    return f"{KEY_PREFIX}_{key_id}_{secret}", key_id, secret


def create_api_key(storage: "Storage", tenant: str, label: str | None = None) -> str:
    """Create a key for ``tenant`` (the tenant is created if new); returns the full key (shown once)."""
    tenant = tenant.strip()
    if not tenant or len(tenant) > 128:
        raise ValueError("tenant name must be 1-128 characters")
    full, key_id, secret = generate_key()
    storage.add_api_key(tenant, key_id, hash_secret(secret), label)
    return full


def parse_key(key: str) -> tuple[str, str] | None:
    m = _KEY_RE.match(key.strip())
    return (m.group(1), m.group(2)) if m else None


class Authenticator:
    """Verifies API keys against the database, with a short per-process cache."""

    def __init__(self, storage: "Storage", cache_s: float = 30.0):
        self.storage = storage
        self.cache_s = cache_s
        self._pepper = secrets.token_bytes(32)
        self._cache: dict[bytes, tuple["Principal", float]] = {}
        self._lock = threading.Lock()

    def verify(self, key: str | None) -> "Principal | None":
        """The principal of a valid, unrevoked key, else None (blocking: call it from a worker thread)."""
        if not key:
            return None
        tag = hmac.new(self._pepper, key.encode("utf-8", "surrogatepass"), hashlib.sha256).digest()
        now = time.monotonic()
        with self._lock:
            hit = self._cache.get(tag)
        if hit is not None and hit[1] > now:
            return hit[0]
        parsed = parse_key(key)
        if parsed is None:
            return None
        key_id, secret = parsed
        found = self.storage.find_key(key_id)
        if found is None:
            verify_secret(secret, _DUMMY_HASH)  # same work whether or not the key id exists
            return None
        stored, principal = found
        if not verify_secret(secret, stored):
            return None
        with self._lock:
            if len(self._cache) > 10_000:
                self._cache = {k: v for k, v in self._cache.items() if v[1] > now}
            self._cache[tag] = (principal, now + self.cache_s)
        return principal

    def forget(self) -> None:
        with self._lock:
            self._cache.clear()
