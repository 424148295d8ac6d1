"""API keys and tenants.

A key is ``qsk_<id>_<secret>``: ``id`` is public (it names the key in ``qshape keys list`` and
``revoke``), only ``sha256(secret)`` is stored.  Each key belongs to a tenant; a tenant sees only
its own datasets and jobs.

With no active key at all, a server bound to loopback serves everyone as the tenant ``local``
(``qshape keys create --tenant local`` later gives a key to the same data).  A server bound
beyond loopback never does: ``qshape serve`` refuses to start there without keys, and if every
key is revoked while it runs, requests get 401.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import dataclass
from typing import Optional

from sqlalchemy import select

from .db import ApiKey, Database, Tenant, new_id, utcnow

__all__ = ["Principal", "create_key", "list_keys", "revoke_key", "authenticate", "any_active_keys", "tenant_id_for",
           "LOCAL_TENANT", "KeyError_"]

KEY_PREFIX = "qsk"
LOCAL_TENANT = "local"


class KeyError_(ValueError):
    """A key operation failed (unknown key id, bad tenant name)."""


@dataclass(frozen=True)
class Principal:
    tenant_id: str
    tenant: str
    key_id: Optional[str]  # None: anonymous on loopback


def _hash(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def tenant_id_for(db: Database, name: str) -> str:
    """The id of tenant ``name``, created if new."""
    with db.session() as s:
        tid = s.execute(select(Tenant.id).where(Tenant.name == name)).scalar_one_or_none()
        if tid is not None:
            return tid
        tenant = Tenant(id=new_id("tn"), name=name)
        s.add(tenant)
        try:
            s.commit()
            return tenant.id
        except Exception:  # created concurrently
            s.rollback()
            return s.execute(select(Tenant.id).where(Tenant.name == name)).scalar_one()


def create_key(db: Database, tenant: str, name: str = "") -> tuple[str, str]:
    """Create a key for ``tenant``; returns (key id, the full key). The key is shown only now."""
    tenant = tenant.strip()
    if not tenant or len(tenant) > 200:
        raise KeyError_("a tenant name of 1 to 200 characters is required")
    tid = tenant_id_for(db, tenant)
    key_id = secrets.token_hex(6)
    secret = secrets.token_urlsafe(32)
    with db.session() as s:
        s.add(ApiKey(id=key_id, tenant_id=tid, name=name, secret_sha256=_hash(secret)))
        s.commit()
    return key_id, f"{KEY_PREFIX}_{key_id}_{secret}"


def list_keys(db: Database) -> list[dict]:
    with db.session() as s:
        rows = s.execute(select(ApiKey, Tenant.name).join(Tenant, Tenant.id == ApiKey.tenant_id).order_by(ApiKey.created_at)).all()
    return [
        {"id": k.id, "tenant": tenant, "name": k.name, "created_at": k.created_at.isoformat() + "Z",
         "revoked_at": None if k.revoked_at is None else k.revoked_at.isoformat() + "Z"}
        for k, tenant in rows
    ]


def revoke_key(db: Database, key_id: str) -> None:
    with db.session() as s:
        key = s.get(ApiKey, key_id)
        if key is None:
            raise KeyError_(f"no API key with id {key_id!r}")
        if key.revoked_at is None:
            key.revoked_at = utcnow()
            s.commit()


def any_active_keys(db: Database) -> bool:
    with db.session() as s:
        return s.execute(select(ApiKey.id).where(ApiKey.revoked_at.is_(None)).limit(1)).first() is not None


def authenticate(db: Database, token: str) -> Optional[Principal]:
    """The principal of a bearer token, or None if it is malformed, unknown or revoked."""
    parts = token.split("_", 2)
    if len(parts) != 3 or parts[0] != KEY_PREFIX:
        return None
    key_id, secret = parts[1], parts[2]
    with db.session() as s:
        row = s.execute(
            select(ApiKey, Tenant.name).join(Tenant, Tenant.id == ApiKey.tenant_id).where(ApiKey.id == key_id)
        ).first()
    if row is None:
        hmac.compare_digest(_hash(secret), "0" * 64)  # same work for unknown ids
        return None
    key, tenant = row
    if not hmac.compare_digest(_hash(secret), key.secret_sha256) or key.revoked_at is not None:
        return None
    return Principal(key.tenant_id, tenant, key.id)
