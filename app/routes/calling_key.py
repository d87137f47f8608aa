"""GET /v1/keys/me: the calling key's role and label, so a client can show only what the key may do."""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel, ConfigDict, Field

from app.deps import LookupKey
from app.problems import problems

router = APIRouter(prefix="/v1", tags=["keys"])


class KeyOut(BaseModel):
    """The key that sent the request (never its secret)."""

    model_config = ConfigDict(json_schema_extra={"examples": [{"id": 3, "role": "enroll", "label": "stand crew"}]})

    id: int = Field(description="The key's id (as `barkid keys list` shows it)")
    role: str = Field(description="lookup | identify | enroll | admin; each may do everything below it")
    label: str | None = Field(description="Who or what the key is for, as given at `barkid keys create --label`")


@router.get("/keys/me", response_model=KeyOut, operation_id="getCurrentKey", responses=problems(401, 422))
def current_key(caller: LookupKey) -> KeyOut:
    """The role and label of the key in `X-API-Key`. Any valid key may ask (role lookup or higher)."""
    return KeyOut(id=caller.key_id, role=caller.role.name, label=caller.label)
