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

import collections
import hashlib
import hmac
import logging
import re
import secrets
import threading
import time
from collections.abc import Callable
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
    storage.tenants.add_key(tenant, key_id, hash_secret(secret), label)
    return full


def parse_key(key: str) -> tuple[str, str] | None:
    m = _KEY_RE.match(key.strip())
    return (m.group(1), m.group(2)) if m else None


class Authenticator:
    """Verifies API keys against the database, with a short per-process cache (``cache_s`` on ``clock``, a
    monotonic clock: ``ServiceContext.clock.monotonic``)."""

    def __init__(self, storage: Storage, cache_s: float = 30.0, clock: Callable[[], float] = time.monotonic):
        self.storage = storage
        self.cache_s = cache_s
        self._clock = clock
        self._pepper = secrets.token_bytes(32)
        self._cache: dict[bytes, tuple[Principal, float]] = {}
        self._lock = threading.Lock()

    def cached(self, key: str | None) -> Principal | None:
        """The principal of a key verified within the last ``cache_s`` seconds, else None (no database, no hash)."""
        if not key:
            return None
        hit = self._cache.get(self._tag(key))
        return hit[0] if hit is not None and hit[1] > self._clock() else None

    def _tag(self, key: str) -> bytes:
        return hmac.new(self._pepper, key.encode("utf-8", "surrogatepass"), hashlib.sha256).digest()

    def verify(self, key: str | None) -> Principal | None:
        """The principal of a valid, unrevoked key, else None (blocking: call it from a worker thread)."""
        if not key:
            return None
        tag = self._tag(key)
        now = self._clock()
        with self._lock:
            hit = self._cache.get(tag)
        if hit is not None and hit[1] > now:
            return hit[0]
        parsed = parse_key(key)
        if parsed is None:
            return None
        key_id, secret = parsed
        found = self.storage.tenants.find_key(key_id)
        if found is None:
            verify_secret(secret, _DUMMY_HASH)  # same work whether or not the key id exists
            return None
        stored, principal = found
        if not verify_secret(secret, stored):
            return None
        if is_legacy_hash(stored):  # an scrypt hash from before: store the cheap keyed hash from now on
            try:
                self.storage.tenants.update_key_hash(key_id, stored, hash_secret(secret))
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
    """Failed authentications per client address in a moving window of ``window_s`` (60 s); per worker process.

    An address over the limit is refused (429 / close 1008) before its key is even looked up, unless the key is one
    this worker verified recently (a legitimate client behind the same address keeps working).

    Checking the limit and counting the attempt are one step (:meth:`reserve`): an attempt being verified holds a
    place under the limit until its outcome is known (:meth:`release`), a failure then keeps it for the window, a
    success gives it back. Checking first and recording the failure after the verification, as before issue 22, let
    300 concurrent requests with bogus keys from one address all pass the check: 91 (SQLite) / 269 (PostgreSQL)
    401s against a limit of 60. The counting is done here rather than with ``limits``' moving window, which has no
    way to give a place back, so a success would have counted as a failure. ``reserve`` and ``release`` run on the
    worker's event loop (no await between the check and the count); a lock makes them safe from threads too.

    ``clock`` is a monotonic clock (seconds; the service gives ``ServiceContext.clock.monotonic``,
    physiopose.service.clock): a failure at ``t`` counts while ``clock() < t + window_s``.
    """

    MAX_ADDRESSES = 100_000
    """Addresses remembered at most; beyond, those without a failure inside the window are forgotten."""

    def __init__(self, per_minute: int, window_s: float = 60.0, clock: Callable[[], float] = time.monotonic):
        self.per_minute = per_minute
        self.window_s = window_s
        self._clock = clock
        self._failures: dict[str, collections.deque[float]] = {}
        self._pending: collections.Counter[str] = collections.Counter()
        self._lock = threading.Lock()

    def _recent(self, address: str, now: float) -> collections.deque[float]:
        times = self._failures.get(address)
        if times is None:
            return collections.deque()
        while times and times[0] <= now - self.window_s:
            times.popleft()
        if not times:
            del self._failures[address]
        return times

    def reserve(self, address: str) -> float | None:
        """Count an attempt of ``address``: None if it may try now (call :meth:`release` with its outcome), else the
        seconds until it may try again (nothing counted)."""
        if self.per_minute <= 0:
            return None
        with self._lock:
            now = self._clock()
            times = self._recent(address, now)
            if len(times) + self._pending[address] >= self.per_minute:
                # the oldest failure leaves the window first; attempts in flight resolve within a second
                return max(1.0, times[0] + self.window_s - now) if len(times) >= self.per_minute else 1.0
            self._pending[address] += 1
            return None

    def release(self, address: str, failed: bool) -> None:
        """The outcome of an attempt :meth:`reserve` let through: a failure stays counted for the window, a success
        does not."""
        if self.per_minute <= 0:
            return
        with self._lock:
            self._pending[address] -= 1
            if self._pending[address] <= 0:
                del self._pending[address]
            if failed:
                if address not in self._failures and len(self._failures) >= self.MAX_ADDRESSES:
                    self._forget_old(self._clock())
                self._failures.setdefault(address, collections.deque()).append(self._clock())

    def _forget_old(self, now: float) -> None:
        for address in list(self._failures):
            self._recent(address, now)

    def blocked(self, address: str) -> float | None:
        """Seconds until ``address`` may try again, or None if it may try now (counts nothing)."""
        if self.per_minute <= 0:
            return None
        with self._lock:
            now = self._clock()
            times = self._recent(address, now)
            if len(times) + self._pending[address] < self.per_minute:
                return None
            return max(1.0, times[0] + self.window_s - now) if len(times) >= self.per_minute else 1.0
