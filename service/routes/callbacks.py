"""``/v1/callbacks/secret``: the tenant's secret for signing job callbacks (:mod:`service.callbacks`)."""

from __future__ import annotations

from datetime import datetime

from fastapi import APIRouter, Depends
from pydantic import BaseModel, Field

from .. import callbacks
from ..auth import Principal
from ..db import utcnow
from ..deps import Services, principal, services
from .common import aware, errors

router = APIRouter(prefix="/v1/callbacks", tags=["callbacks"], responses=errors(401, 403, 429))


class CallbackSecretOut(BaseModel):
    secret: str = Field(..., description="HMAC-SHA256 key of X-Qshape-Signature; shown only now")
    created_at: datetime


@router.post("/secret", status_code=201, response_model=CallbackSecretOut, summary="Make or replace the callback secret")
def make_secret(who: Principal = Depends(principal), svc: Services = Depends(services)):
    """A new secret for the tenant's job callbacks, replacing any earlier one (callbacks sent from
    now on are signed with it).  It is shown in this answer only."""
    return CallbackSecretOut(secret=callbacks.new_secret(svc.db, who.tenant_id), created_at=aware(utcnow()))
