"""Pydantic building blocks shared by every domain's request and response bodies."""

from __future__ import annotations

from typing import Annotated, Generic, TypeVar

from pydantic import BaseModel, ConfigDict, Field

# JSON `NaN`/`Infinity` parse as floats; every float a client sends must be finite.
Finite = Annotated[float, Field(allow_inf_nan=False)]

# Ids the service hands out are UUIDs; anything outside this alphabet cannot name a resource.
ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
Id = Annotated[str, Field(pattern=ID_PATTERN, examples=["3f1c0e62-2b1f-4a38-9a43-4c7c3f0c1a10"])]
# Names are shown to people and stored as text: printable characters only (no NUL, no controls).
NO_CONTROL_CHARACTERS = r"^[^\x00-\x1f\x7f]+$"
Name = Annotated[str, Field(min_length=1, max_length=200, pattern=NO_CONTROL_CHARACTERS)]
Label = Annotated[str, Field(min_length=1, max_length=64, pattern=NO_CONTROL_CHARACTERS)]

T = TypeVar("T")


class Body(BaseModel):
    """A request body: unknown fields are refused rather than silently ignored."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class Page(BaseModel, Generic[T]):
    """One page of a list, newest first."""

    items: list[T]
    total: int = Field(description="How many items the whole list has.")
    limit: int
    offset: int


class FieldError(BaseModel):
    """One field at fault in a request."""

    loc: list[str] = Field(description='Where: `["body", "state"]`, `["path", "policy_id"]`, ...')
    pointer: str | None = Field(description="A JSON Pointer (RFC 6901) into the body, for a body field.")
    message: str
    type: str = Field(description="A machine-readable kind, e.g. `missing`, `finite_number`, `state_length`.")


class Problem(BaseModel):
    """An error, as RFC 9457 `application/problem+json`: every 4xx and 5xx answer of this API."""

    type: str = Field(description="A URI reference naming the problem.", examples=["/problems/conflict"])
    title: str = Field(description="The status code's phrase.", examples=["Not Found"])
    status: int = Field(examples=[404])
    detail: str = Field(description="What went wrong, and what to do about it.")
    errors: list[FieldError] | None = Field(None, description="The fields at fault, for validation errors.")
