"""Swagger UI and ReDoc pages from assets the service serves itself: no CDN, they work offline.

One pair of pages per OpenAPI document: the service's API (/docs, /redoc of /openapi.json) and
Personalizer's, a document of its own (/personalizer/docs, /personalizer/redoc of
/personalizer/openapi.json; service/personalizer/openapi.py says why it is separate). Both load
the same assets, mounted once by the main application.
"""

from __future__ import annotations

from importlib.resources import files

from fastapi import FastAPI
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

# Swagger UI's and ReDoc's files, as the fastapi-offline wheel ships them (package data, read
# through importlib rather than a private constant of the package).
DOCS_ASSETS = files("fastapi_offline") / "static"
ASSETS_URL = "/static/docs"


def mount_docs_assets(app: FastAPI) -> None:
    app.mount(ASSETS_URL, StaticFiles(directory=str(DOCS_ASSETS)), name="docs-assets")


def add_docs_pages(app: FastAPI, *, openapi_url: str) -> None:
    """`/docs` and `/redoc` on `app`, showing the document at `openapi_url` (its path as a browser
    asks for it: a mounted application's own includes the mount)."""

    @app.get("/docs", include_in_schema=False)
    def docs() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=openapi_url,
            title=f"{app.title} - docs",
            swagger_js_url=f"{ASSETS_URL}/swagger-ui-bundle.js",
            swagger_css_url=f"{ASSETS_URL}/swagger-ui.css",
            swagger_favicon_url=f"{ASSETS_URL}/favicon.png",
        )

    @app.get("/redoc", include_in_schema=False)
    def redoc() -> HTMLResponse:
        return get_redoc_html(
            openapi_url=openapi_url,
            title=f"{app.title} - ReDoc",
            redoc_js_url=f"{ASSETS_URL}/redoc.standalone.js",
            redoc_favicon_url=f"{ASSETS_URL}/favicon.png",
            with_google_fonts=False,
        )
