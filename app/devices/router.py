from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from app.audit import service as audit
from app.auth.deps import Admin, Reader
from app.auth.routing import ServiceRoute
from app.core.db import ReadSession, WriteSession
from app.core.openapi import problems
from app.core.pagination import decode_int_cursor, decode_str_cursor, encode_cursor
from app.devices import service
from app.devices.schemas import (
    AuditEventRead,
    AuditList,
    DeviceCreate,
    DeviceList,
    DevicePatch,
    DeviceRead,
)

router = APIRouter(prefix="/v1/devices", tags=["devices"], route_class=ServiceRoute)

Limit = Annotated[int, Query(ge=1, le=500, description="Page size.")]
Cursor = Annotated[str | None, Query(description="The `next` of the previous page.")]


@router.post("", status_code=201, response_model=DeviceRead, responses=problems(401, 403, 409, 422))
def create_device(body: DeviceCreate, session: WriteSession, principal: Admin) -> DeviceRead:
    """Create a device with its fit profile (validated now, not at the first fit)."""
    device = service.create_device(session, body, actor=principal.key_id)
    return service.to_read(device, None)


@router.get("", response_model=DeviceList, responses=problems(401, 422))
def list_devices(
    session: ReadSession, _: Reader, limit: Limit = 100, cursor: Cursor = None
) -> DeviceList:
    """List devices by id, with their active versions."""
    after = decode_str_cursor(cursor)
    devices = service.list_devices(session, limit=limit, after=after)
    active = service.active_versions(session, [d.id for d in devices])
    due = service.due_status(session, devices)
    items = [service.to_read(d, active.get(d.id), due[d.id]) for d in devices]
    nxt = encode_cursor(devices[-1].id) if len(devices) == limit else None
    return DeviceList(items=items, next=nxt)


@router.get("/{device_id}", response_model=DeviceRead, responses=problems(401, 404))
def get_device(device_id: str, session: ReadSession, _: Reader) -> DeviceRead:
    """One device with its profile, resolved parameters and active version."""
    device = service.get_device(session, device_id)
    active = service.active_versions(session, [device_id]).get(device_id)
    return service.to_read(device, active, service.due_status(session, [device])[device_id])


@router.patch("/{device_id}", response_model=DeviceRead, responses=problems(401, 403, 404, 422))
def update_device(
    device_id: str, body: DevicePatch, session: WriteSession, principal: Admin
) -> DeviceRead:
    """Change name, description or profile; the change is recorded in the audit log."""
    device = service.update_device(session, device_id, body, actor=principal.key_id)
    active = service.active_versions(session, [device_id]).get(device_id)
    return service.to_read(device, active, service.due_status(session, [device])[device_id])


@router.get("/{device_id}/audit", response_model=AuditList, responses=problems(401, 404))
def device_audit(
    device_id: str, session: ReadSession, _: Reader, limit: Limit = 100, cursor: Cursor = None
) -> AuditList:
    """The device's audit log (profile changes, activations), newest first."""
    service.get_device(session, device_id)
    events = audit.list_for_device(
        session, device_id, limit=limit, before_id=decode_int_cursor(cursor)
    )
    nxt = encode_cursor(events[-1].id) if len(events) == limit else None
    return AuditList(items=[AuditEventRead.model_validate(e) for e in events], next=nxt)
