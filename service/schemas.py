"""Pydantic building blocks shared by every domain's request and response bodies."""

from __future__ import annotations

from typing import Annotated, Generic, TypeVar

from pydantic import BaseModel, ConfigDict, Field

# JSON `NaN`/`Infinity` parse as floats; every float a client sends must be finite.
Finite = Annotated[float, Field(allow_inf_nan=False)]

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
