"""Typed FastAPI dependencies of the policies routes."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.writes.writer import Writer


async def get_writer(request: Request) -> Writer:
    writer: Writer = request.app.state.writer
    return writer


WriterDep = Annotated[Writer, Depends(get_writer)]
