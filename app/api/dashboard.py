"""The dashboard: one HTML page and its static files, served by the API itself at /dashboard.

No build step: the files under app/static/dashboard are served as they are. Each file is read once,
gzip-compressed once and given a content hash; the page is rendered with an import map that points every
module at `?v=<hash>`, so the files are cached for a year (immutable) and a new release is fetched at once,
while the page itself is revalidated on every load (ETag). Everything the page shows comes from the API.
"""

from __future__ import annotations

import base64
import gzip
import hashlib
import json
import mimetypes
import threading
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from fastapi import APIRouter, Request
from fastapi.responses import RedirectResponse, Response

from app.services.errors import NotFound

STATIC = Path(__file__).resolve().parents[1] / "static" / "dashboard"
BASE = "/dashboard/"
ASSET_BASE = "/dashboard/static/"
PLACEHOLDER_MAP = "<!--importmap-->"
IMMUTABLE = "public, max-age=31536000, immutable"
REVALIDATE = "no-cache"
TYPES = {
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".html": "text/html; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
    ".txt": "text/plain; charset=utf-8",
    "": "text/plain; charset=utf-8",  # LICENSE files
}
COMPRESSIBLE = (".js", ".css", ".html", ".svg", ".txt", "")


@dataclass(frozen=True)
class Asset:
    body: bytes
    gzipped: bytes | None
    media_type: str
    version: str

    @property
    def etag(self) -> str:
        return f'"{self.version}"'


def _asset(body: bytes, suffix: str) -> Asset:
    media_type = TYPES.get(suffix) or mimetypes.guess_type(f"x{suffix}")[0] or "application/octet-stream"
    gzipped = gzip.compress(body, compresslevel=9, mtime=0) if suffix in COMPRESSIBLE else None
    if gzipped is not None and len(gzipped) >= len(body):
        gzipped = None
    return Asset(body, gzipped, media_type, hashlib.sha256(body).hexdigest()[:16])


class Bundle:
    """The static files and the rendered page, loaded once per process."""

    def __init__(self, root: Path) -> None:
        self.assets: dict[str, Asset] = {}
        for path in sorted(root.rglob("*")):
            name = path.relative_to(root).as_posix()
            if path.is_file() and name != "index.html" and not name.startswith("."):
                self.assets[name] = _asset(path.read_bytes(), path.suffix.lower())
        imports = {ASSET_BASE + name: self.url(name) for name in self.assets if name.endswith(".js")}
        importmap = json.dumps({"imports": imports}, indent=1, sort_keys=True)
        self.importmap_hash = base64.b64encode(hashlib.sha256(importmap.encode()).digest()).decode()
        html = (root / "index.html").read_text(encoding="utf-8")
        html = html.replace(PLACEHOLDER_MAP, f'<script type="importmap">{importmap}</script>')
        for name in self.assets:
            html = html.replace("{{" + name + "}}", self.url(name))
        self.page = _asset(html.encode("utf-8"), ".html")

    def url(self, name: str) -> str:
        return f"{ASSET_BASE}{name}?v={self.assets[name].version}"

    @property
    def csp(self) -> str:
        return "; ".join(
            (
                "default-src 'none'",
                f"script-src 'self' 'sha256-{self.importmap_hash}'",
                "style-src 'self' 'unsafe-inline'",
                "img-src 'self' data: blob:",
                "connect-src 'self'",
                "base-uri 'none'",
                "form-action 'none'",
                "frame-ancestors 'none'",
            )
        )


_bundle: Bundle | None = None
_lock = threading.Lock()


def bundle() -> Bundle:
    global _bundle
    with _lock:
        if _bundle is None:
            _bundle = Bundle(STATIC)
        return _bundle


def _send(request: Request, asset: Asset, cache: str, extra: dict[str, str] | None = None) -> Response:
    headers = {
        "Cache-Control": cache,
        "ETag": asset.etag,
        "Vary": "Accept-Encoding",
        "X-Content-Type-Options": "nosniff",
        **(extra or {}),
    }
    if asset.etag in request.headers.get("if-none-match", ""):
        return Response(status_code=304, headers=headers)
    body = asset.body
    if asset.gzipped is not None and "gzip" in request.headers.get("accept-encoding", "").lower():
        body = asset.gzipped
        headers["Content-Encoding"] = "gzip"
    if request.method == "HEAD":
        headers["Content-Length"] = str(len(body))
        return Response(status_code=200, headers=headers, media_type=asset.media_type)
    return Response(body, headers=headers, media_type=asset.media_type)


router = APIRouter(include_in_schema=False)


@router.get("/dashboard")
async def dashboard_redirect() -> RedirectResponse:
    return RedirectResponse(BASE, status_code=308)


@router.api_route(BASE, methods=["GET", "HEAD"])
async def dashboard_page(request: Request) -> Response:
    """The page (no data in it: it asks the API for everything once it has a key)."""
    page = bundle()
    extra = {
        "Content-Security-Policy": page.csp,
        "Referrer-Policy": "no-referrer",
        "X-Frame-Options": "DENY",
    }
    return _send(request, page.page, REVALIDATE, extra)


@router.api_route(ASSET_BASE + "{name:path}", methods=["GET", "HEAD"])
async def dashboard_asset(name: str, request: Request) -> Response:
    parts = PurePosixPath(name).parts
    asset = bundle().assets.get(name) if ".." not in parts else None
    if asset is None:
        raise NotFound(f"There is no dashboard file {name}.")
    cache = IMMUTABLE if request.query_params.get("v") == asset.version else REVALIDATE
    return _send(request, asset, cache)
