"""What every Personalizer route takes: the key's loop owner and the loops, for both API shapes.

Keys: `Ocp-Apim-Subscription-Key` must be one of our API keys when `PGS_AUTH=required` (each key
has its own loop); with authentication disabled the header is not checked and there is one loop.
Both dependencies are async, so that a route pays no thread hop for them.
"""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

from fastapi import Depends, Header, Request

from service.personalizer.errors import PersonalizerError
from service.personalizer.models import ANONYMOUS_OWNER
from service.personalizer.service import Personalizer

KEY_HEADER = "Ocp-Apim-Subscription-Key"
ACCESS_DENIED = (
    "Access denied due to invalid subscription key or wrong API endpoint. "
    f"Send one of this service's API keys (`pgs keys create NAME`) in the {KEY_HEADER} header."
)


async def owner_of(state: Any, key: str | None) -> str:
    """The loop's owner: the API key's id, or the one anonymous loop without authentication.

    SQLite answers the key's primary-key read in microseconds, so it is made inline (as
    service/api/auth.py does); PostgreSQL's round trip is made in a thread."""
    if state.settings.auth != "required":
        return ANONYMOUS_OWNER
    key_id = None
    if key and state.keys.engine.dialect.name == "sqlite":
        key_id = state.keys.key_id_for(key.strip())
    elif key:
        key_id = await asyncio.to_thread(state.keys.key_id_for, key.strip())
    if key_id is None:
        raise PersonalizerError(401, "401", ACCESS_DENIED)
    return str(key_id)


async def _owner(request: Request, key: Annotated[str | None, Header(alias=KEY_HEADER)] = None) -> str:
    return await owner_of(request.app.state, key)


Owner = Annotated[str, Depends(_owner)]


async def _personalizer(request: Request) -> Personalizer:
    personalizer: Personalizer = request.app.state.personalizer
    return personalizer


Loops = Annotated[Personalizer, Depends(_personalizer)]
