"""Tenants and their API keys: the principals requests authenticate as (:mod:`physiopose.service.auth` hashes
and checks the keys; this module stores them)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sqlalchemy import delete, func, select, update
from sqlalchemy.engine import Engine
from sqlalchemy.orm import sessionmaker

from physiopose.service.db.backend import rowcount
from physiopose.service.db.tables import ActiveStream, ApiKey, Participant, Tenant, iso, utcnow


@dataclass(frozen=True)
class Principal:
    """Who a request is: the tenant and the API key that authenticated it."""

    tenant_id: int
    tenant: str
    api_key_id: int
    key_id: str


class TenantRepository:
    """The ``tenants`` and ``api_keys`` tables (synchronous: the app calls it from a worker thread)."""

    def __init__(self, engine: Engine):
        self.Session = sessionmaker(engine, expire_on_commit=False)

    def get_or_create(self, name: str) -> int:
        """The id of tenant ``name``, created if new."""
        with self.Session.begin() as s:
            t = s.scalar(select(Tenant).where(Tenant.name == name))
            if t is None:
                t = Tenant(name=name)
                s.add(t)
                s.flush()
            return t.id

    def add_key(self, tenant_name: str, key_id: str, hash_text: str, label: str | None = None) -> None:
        """Store a new key of ``tenant_name`` (the tenant is created if new)."""
        tenant_id = self.get_or_create(tenant_name)
        with self.Session.begin() as s:
            s.add(ApiKey(key_id=key_id, tenant_id=tenant_id, hash=hash_text, label=label))

    def update_key_hash(self, key_id: str, old_hash: str, new_hash: str) -> bool:
        """Replace a key's stored hash if it is still ``old_hash`` (re-hashing a legacy key)."""
        with self.Session.begin() as s:
            res = s.execute(
                update(ApiKey).where(ApiKey.key_id == key_id, ApiKey.hash == old_hash).values(hash=new_hash)
            )
            return rowcount(res) > 0

    def invalid_key_ids(self, api_key_ids: list[int]) -> set[int]:
        """Those of ``api_key_ids`` (``api_keys.id``) that are revoked or no longer exist."""
        if not api_key_ids:
            return set()
        with self.Session() as s:
            valid = set(s.scalars(select(ApiKey.id).where(ApiKey.id.in_(api_key_ids), ApiKey.revoked_at.is_(None))))
        return set(api_key_ids) - valid

    def list_all(self) -> list[dict[str, Any]]:
        """Every tenant with its numbers of keys and participants (``physiopose tenants list``)."""
        with self.Session() as s:
            rows = s.execute(select(Tenant.name, Tenant.created_at).order_by(Tenant.name)).all()
            out = []
            for name, created in rows:
                tid = s.scalar(select(Tenant.id).where(Tenant.name == name))
                out.append(
                    {
                        "tenant": name,
                        "created_at": iso(created),
                        "keys": s.scalar(select(func.count()).select_from(ApiKey).where(ApiKey.tenant_id == tid)),
                        "participants": s.scalar(
                            select(func.count()).select_from(Participant).where(Participant.tenant_id == tid)
                        ),
                    }
                )
            return out

    def delete(self, name: str) -> dict[str, int] | None:
        """Delete a tenant with all its keys, participants and stream rows; counts deleted, or None if unknown.

        Explicit deletes, not only the foreign keys' ON DELETE CASCADE (SQLite enforces those only with
        ``PRAGMA foreign_keys=ON``, which another client of the file may not have set).
        """
        with self.Session.begin() as s:
            tid = s.scalar(select(Tenant.id).where(Tenant.name == name))
            if tid is None:
                return None
            key_ids = select(ApiKey.id).where(ApiKey.tenant_id == tid)
            streams = rowcount(s.execute(delete(ActiveStream).where(ActiveStream.api_key_id.in_(key_ids))))
            participants = rowcount(s.execute(delete(Participant).where(Participant.tenant_id == tid)))
            keys = rowcount(s.execute(delete(ApiKey).where(ApiKey.tenant_id == tid)))
            s.execute(delete(Tenant).where(Tenant.id == tid))
            return {"keys": keys, "participants": participants, "streams": streams}

    def find_key(self, key_id: str) -> tuple[str, Principal] | None:
        """``(stored hash, principal)`` of an unrevoked key, or None."""
        with self.Session() as s:
            row = s.execute(
                select(ApiKey, Tenant)
                .join(Tenant, Tenant.id == ApiKey.tenant_id)
                .where(ApiKey.key_id == key_id, ApiKey.revoked_at.is_(None))
            ).first()
            if row is None:
                return None
            key, tenant = row
            return key.hash, Principal(tenant.id, tenant.name, key.id, key.key_id)

    def list_keys(self, tenant_name: str | None = None) -> list[dict[str, Any]]:
        """Every key (of ``tenant_name``, if given), revoked ones included, without its hash."""
        with self.Session() as s:
            q = select(ApiKey, Tenant).join(Tenant, Tenant.id == ApiKey.tenant_id).order_by(ApiKey.id)
            if tenant_name is not None:
                q = q.where(Tenant.name == tenant_name)
            return [
                {
                    "key_id": k.key_id,
                    "tenant": t.name,
                    "label": k.label,
                    "created_at": iso(k.created_at),
                    "revoked_at": iso(k.revoked_at),
                }
                for k, t in s.execute(q).all()
            ]

    def revoke_key(self, key_id: str) -> bool:
        """Mark the key revoked (True), or False if there is no such unrevoked key."""
        with self.Session.begin() as s:
            res = s.execute(
                update(ApiKey).where(ApiKey.key_id == key_id, ApiKey.revoked_at.is_(None)).values(revoked_at=utcnow())
            )
            return rowcount(res) > 0
