"""The Personalizer routes' dependencies: the caller's loop owner (from its key) and the loops."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Header, Request

from service.personalizer.errors import PersonalizerError
from service.personalizer.models import ANONYMOUS_OWNER
from service.personalizer.service import Personalizer

KEY_HEADER = "Ocp-Apim-Subscription-Key"
ACCESS_DENIED = (
    "Access denied due to invalid subscription key or wrong API endpoint. "
    f"Send one of this service's API keys (`pgs keys create NAME`) in the {KEY_HEADER} header."
)


def _owner(request: Request, key: Annotated[str | None, Header(alias=KEY_HEADER)] = None) -> str:
    """The loop's owner: the API key's id, or the one anonymous loop without authentication."""
    state = request.app.state
    if state.settings.auth != "required":
        return ANONYMOUS_OWNER
    key_id = state.keys.key_id_for(key.strip()) if key else None
    if key_id is None:
        raise PersonalizerError(401, "401", ACCESS_DENIED)
    return str(key_id)


Owner = Annotated[str, Depends(_owner)]


def _personalizer(request: Request) -> Personalizer:
    personalizer: Personalizer = request.app.state.personalizer
    return personalizer


Loops = Annotated[Personalizer, Depends(_personalizer)]
