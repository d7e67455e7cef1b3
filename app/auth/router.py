from __future__ import annotations

from fastapi import APIRouter

from app.auth import service
from app.auth.deps import Admin
from app.auth.routing import ServiceRoute
from app.auth.schemas import KeyCreate, KeyCreated, KeyList, KeyRead
from app.core.db import ReadSession, WriteSession
from app.core.openapi import problems

router = APIRouter(prefix="/v1/keys", tags=["keys"], route_class=ServiceRoute)


@router.post("", status_code=201, response_model=KeyCreated, responses=problems(401, 403, 422))
def create_key(body: KeyCreate, session: WriteSession, principal: Admin) -> KeyCreated:
    """Create an API key; its secret is returned in this response only."""
    key, secret = service.create_key(session, body.role, body.label, actor=principal.key_id)
    return KeyCreated(id=key.id, role=key.role, label=key.label, secret=secret)


@router.get("", response_model=KeyList, responses=problems(401, 403))
def list_keys(session: ReadSession, _: Admin) -> KeyList:
    """List API keys (never their secrets)."""
    return KeyList(items=[KeyRead.model_validate(k) for k in service.list_keys(session)])


@router.delete("/{key_id}", response_model=KeyRead, responses=problems(401, 403, 404))
def revoke_key(key_id: str, session: WriteSession, principal: Admin) -> KeyRead:
    """Revoke an API key; it stops working at once in this process."""
    key = service.revoke_key(session, key_id, actor=principal.key_id)
    return KeyRead.model_validate(key)
