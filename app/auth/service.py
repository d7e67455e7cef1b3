"""API keys: creation, hashing, verification (cached per process), revocation.

Secrets are 32 random bytes (URL-safe base64) prefixed with ``calib_``; being
high-entropy, a plain SHA-256 is the right hash (a slow password hash would only
slow every request down). Verification results are cached for
``active_cache_seconds``: a revoked key stops working in the process that revoked
it as soon as the revocation commits (before its response is sent; a lookup that
began earlier cannot put the old answer back, see :mod:`app.core.invalidation`),
and in other processes within that time.
"""

from __future__ import annotations

import hashlib
import secrets
from dataclasses import dataclass

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.audit import service as audit
from app.auth.models import ROLES, ApiKey
from app.core.db import Database, utcnow
from app.core.errors import AppError
from app.core.invalidation import StampedTtlCache, Topic

ENV_ADMIN_KEY_ID = "key_env_admin"
ROLE_RANK = {role: rank for rank, role in enumerate(ROLES)}
#: Any change to a key (created, revoked, its secret replaced): every process's
#: :class:`KeyCache` forgets what it knew once the change commits.
KEYS_CHANGED = Topic("API keys")


@dataclass(frozen=True)
class Principal:
    """Who is calling: the key's id and role."""

    key_id: str
    role: str

    def has(self, role: str) -> bool:
        return ROLE_RANK[self.role] >= ROLE_RANK[role]

    @property
    def sees_key_labels(self) -> bool:
        """Whether other keys' labels and roles may be shown to this caller (the audit log
        pages, the certificate): admins only, as the keys API lists keys only to them and
        the audit API names keys by id."""
        return self.has("admin")


def hash_secret(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def new_secret() -> str:
    return "calib_" + secrets.token_urlsafe(32)


def create_key(
    session: Session,
    role: str,
    label: str,
    *,
    actor: str | None,
    key_id: str | None = None,
    secret: str | None = None,
) -> tuple[ApiKey, str]:
    """Add a key; returns it with its secret, which is never stored nor shown again."""
    if role not in ROLES:
        raise AppError(
            422,
            f"role must be one of {', '.join(ROLES)}, got {role!r}",
            errors=[{"field": "role", "message": "unknown role"}],
        )
    secret = secret or new_secret()
    key = ApiKey(
        id=key_id or "key_" + secrets.token_hex(6),
        role=role,
        label=label,
        secret_hash=hash_secret(secret),
    )
    session.add(key)
    session.flush()
    audit.record(session, "key.create", actor=actor, key_id=key.id, role=role, label=label)
    KEYS_CHANGED.after_commit(session)
    return key, secret


def list_keys(session: Session) -> list[ApiKey]:
    return list(session.scalars(select(ApiKey).order_by(ApiKey.created_at, ApiKey.id)))


def revoke_key(session: Session, key_id: str, *, actor: str | None) -> ApiKey:
    key = session.get(ApiKey, key_id)
    if key is None:
        raise AppError(404, f"API key {key_id!r} does not exist")
    if key.revoked_at is None:
        key.revoked_at = utcnow()
        audit.record(session, "key.revoke", actor=actor, key_id=key_id)
        session.flush()
    KEYS_CHANGED.after_commit(session)
    return key


def ensure_env_admin_key(session: Session, secret: str) -> None:
    """Make the key with id ``key_env_admin`` carry ``secret`` (CALIB_ADMIN_KEY)."""
    wanted = hash_secret(secret)
    key = session.get(ApiKey, ENV_ADMIN_KEY_ID, with_for_update=True)
    if key is None:
        create_key(
            session, "admin", "CALIB_ADMIN_KEY", actor=None, key_id=ENV_ADMIN_KEY_ID, secret=secret
        )
    elif key.secret_hash != wanted or key.revoked_at is not None:
        key.secret_hash, key.revoked_at = wanted, None
        session.flush()
        KEYS_CHANGED.after_commit(session)


def count_admin_keys(session: Session) -> int:
    query = (
        select(func.count())
        .select_from(ApiKey)
        .where(ApiKey.role == "admin", ApiKey.revoked_at.is_(None))
    )
    return int(session.scalar(query) or 0)


class KeyCache(StampedTtlCache[Principal | None]):
    """Secret hash → principal (None: no such key, or revoked), see :mod:`app.core.revalidate`;
    emptied by :data:`KEYS_CHANGED`."""

    def __init__(self, ttl: float, grace: float | None = None) -> None:
        super().__init__(ttl, grace)
        KEYS_CHANGED.subscribe(self)

    def get(self, secret_hash: str) -> tuple[bool, Principal | None]:
        """(True, principal) while fresh; (False, None) otherwise (the history browser's API)."""
        state, principal = self.lookup(secret_hash)
        return (True, principal) if state == "fresh" else (False, None)


def lookup_principal(session: Session, secret_hash: str) -> Principal | None:
    key = session.scalar(select(ApiKey).where(ApiKey.secret_hash == secret_hash))
    if key is None or key.revoked_at is not None:
        return None
    return Principal(key.id, key.role)


def load_principal(db: Database, cache: KeyCache, secret_hash: str) -> Principal | None:
    """Look the key up in the database and cache the answer — unless a change to the keys
    committed while it was being read (then the next request looks again)."""
    stamp = cache.stamp()
    with db.read_session() as session:
        principal = lookup_principal(session, secret_hash)
    cache.put(secret_hash, principal, stamp)
    return principal
