"""API keys: ``ppk_<key id>_<secret>``; only a keyed hash (HMAC-SHA-256) of the secret is stored.

The key id is public (it names the row and appears in logs and ``physiopose keys list``); the secret is 256 random
bits. A secret that random needs no slow password hash: HMAC-SHA-256 keyed with a per-key random salt
(``hmac-sha256$<salt hex>$<digest hex>``) cannot be inverted or brute-forced either, and costs microseconds instead
of scrypt's 40-85 ms, so bogus keys cannot buy CPU. Keys created before this (``scrypt$n$r$p$<salt>$<hash>``) are
still accepted and are re-hashed to HMAC-SHA-256 on their first successful use (no migration needed: the same
column holds both forms). Verification compares in constant time (:func:`hmac.compare_digest`), and does the same
work whether or not the key id exists. A worker remembers a verified key for ``auth_cache_s`` seconds (keyed by a
keyed hash of the whole key, never the key itself).
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import re
import secrets
import threading
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from physiopose.service.db import Principal, Storage

log = logging.getLogger("physiopose.service")

KEY_PREFIX = "ppk"
_KEY_RE = re.compile(r"^ppk_([0-9a-f]{12})_([A-Za-z0-9_-]{20,128})$")
HASH_SCHEME = "hmac-sha256"
SCRYPT_N, SCRYPT_R, SCRYPT_P, SCRYPT_DKLEN = 2**14, 8, 1, 32
"""Parameters of the legacy scrypt hashes (still verified, never created)."""


def hash_secret(secret: str, salt: bytes | None = None) -> str:
    """``hmac-sha256$<salt hex>$<HMAC-SHA-256(salt, secret) hex>`` (a new random 16-byte salt by default)."""
    salt = secrets.token_bytes(16) if salt is None else salt
    digest = hmac.new(salt, secret.encode("utf-8"), hashlib.sha256).hexdigest()
    return f"{HASH_SCHEME}${salt.hex()}${digest}"


def hash_secret_scrypt(
    secret: str, salt: bytes | None = None, n: int = SCRYPT_N, r: int = SCRYPT_R, p: int = SCRYPT_P
) -> str:
    """The legacy form (``scrypt$n$r$p$salt$hash``); kept to test that old keys still verify."""
    salt = secrets.token_bytes(16) if salt is None else salt
    digest = hashlib.scrypt(
        secret.encode("utf-8"), salt=salt, n=n, r=r, p=p, dklen=SCRYPT_DKLEN, maxmem=64 * 1024 * 1024
    )
    return f"scrypt${n}${r}${p}${salt.hex()}${digest.hex()}"


def is_legacy_hash(stored: str) -> bool:
    return stored.startswith("scrypt$")


def verify_secret(secret: str, stored: str) -> bool:
    """Does ``secret`` match the stored hash (either form)? Constant-time comparison."""
    try:
        if stored.startswith(HASH_SCHEME + "$"):
            _algo, salt_hex, digest_hex = stored.split("$")
            expected = bytes.fromhex(digest_hex)
            digest = hmac.new(bytes.fromhex(salt_hex), secret.encode("utf-8"), hashlib.sha256).digest()
        elif stored.startswith("scrypt$"):
            _algo, n, r, p, salt_hex, digest_hex = stored.split("$")
            expected = bytes.fromhex(digest_hex)
            digest = hashlib.scrypt(
                secret.encode("utf-8"),
                salt=bytes.fromhex(salt_hex),
                n=int(n),
                r=int(r),
                p=int(p),
                dklen=len(expected),
                maxmem=64 * 1024 * 1024,
            )
        else:
            return False
    except (ValueError, TypeError):
        return False
    return hmac.compare_digest(digest, expected)


_DUMMY_HASH = hash_secret("x" * 43, salt=b"\0" * 16)


def generate_key() -> tuple[str, str, str]:
    """A new key: ``(full key to give the user, key id, secret)``."""
    key_id = secrets.token_hex(6)
    secret = secrets.token_urlsafe(32)
    return f"{KEY_PREFIX}_{key_id}_{secret}", key_id, secret


def create_api_key(storage: Storage, tenant: str, label: str | None = None) -> str:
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

    def __init__(self, storage: Storage, cache_s: float = 30.0):
        self.storage = storage
        self.cache_s = cache_s
        self._pepper = secrets.token_bytes(32)
        self._cache: dict[bytes, tuple[Principal, float]] = {}
        self._lock = threading.Lock()

    def cached(self, key: str | None) -> Principal | None:
        """The principal of a key verified within the last ``cache_s`` seconds, else None (no database, no hash)."""
        if not key:
            return None
        hit = self._cache.get(self._tag(key))
        return hit[0] if hit is not None and hit[1] > time.monotonic() else None

    def _tag(self, key: str) -> bytes:
        return hmac.new(self._pepper, key.encode("utf-8", "surrogatepass"), hashlib.sha256).digest()

    def verify(self, key: str | None) -> Principal | None:
        """The principal of a valid, unrevoked key, else None (blocking: call it from a worker thread)."""
        if not key:
            return None
        tag = self._tag(key)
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
        if is_legacy_hash(stored):  # an scrypt hash from before: store the cheap keyed hash from now on
            try:
                self.storage.update_key_hash(key_id, stored, hash_secret(secret))
            except Exception:  # noqa: BLE001 - the key is valid; re-hashing is retried on its next use
                log.exception("re-hashing key %s failed", key_id)
        with self._lock:
            if len(self._cache) > 10_000:
                self._cache = {k: v for k, v in self._cache.items() if v[1] > now}
            self._cache[tag] = (principal, now + self.cache_s)
        return principal

    def cached_key_ids(self) -> set[int]:
        """``api_keys.id`` of the keys verified in the cache (the heartbeat re-checks that they are still valid)."""
        with self._lock:
            return {v[0].api_key_id for v in self._cache.values()}

    def forget(self, api_key_ids: set[int]) -> None:
        """Drop the cached verifications of these ``api_keys.id`` values (revoked or deleted keys; the heartbeat)."""
        with self._lock:
            self._cache = {k: v for k, v in self._cache.items() if v[0].api_key_id not in api_key_ids}


class FailureLimiter:
    """Failed authentications per client address (moving window, ``limits``); per worker process.

    An address over the limit is refused (429 / close 1008) before its key is even looked up, unless the key is one
    this worker verified recently (a legitimate client behind the same address keeps working).
    """

    def __init__(self, per_minute: int):
        from limits import RateLimitItemPerMinute
        from limits.storage import MemoryStorage
        from limits.strategies import MovingWindowRateLimiter

        self.per_minute = per_minute
        self._item = RateLimitItemPerMinute(max(1, per_minute))
        self._limiter = MovingWindowRateLimiter(MemoryStorage())

    def blocked(self, address: str) -> float | None:
        """Seconds until ``address`` may try again, or None if it may try now."""
        if self.per_minute <= 0 or self._limiter.test(self._item, address):
            return None
        reset = self._limiter.get_window_stats(self._item, address).reset_time
        return max(1.0, reset - time.time())

    def failed(self, address: str) -> None:
        if self.per_minute > 0:
            self._limiter.hit(self._item, address)
