"""Per-site access tokens with roles, and the FastAPI dependencies that check them.

A token is a random string shown once by :func:`create_token`; the site's store keeps only
its SHA-256 (:class:`~sitelens.store.TokenRow`). Roles: ``operator`` may stream and annotate,
``viewer`` may only read; an operator token also passes every viewer check.

A request carries its token as ``Authorization: Bearer <token>``, as the query parameter
``?token=<token>`` (WebSockets, links) or as the cookie ``sitelens_token`` (the web page).
No token → 401; a token that is wrong for this site, or a viewer token where an operator is
needed → 403; an unknown site → 404.
"""
from __future__ import annotations

import hashlib
import hmac
import logging
import secrets
from dataclasses import dataclass

from fastapi import HTTPException
from starlette.requests import HTTPConnection

from sitelens.errors import InputError
from sitelens.site import Site
from sitelens.store import TokenRow

logger = logging.getLogger(__name__)

ROLES = ("operator", "viewer")
TOKEN_PREFIX = "slt_"
COOKIE = "sitelens_token"


def _sha256(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def create_token(site: Site, role: str, *, label: str = "") -> str:
    """A new random token for ``site`` with ``role``; its hash is committed to the site's store.

    Returns the token itself (shown once; it cannot be recovered from the store).
    """
    if role not in ROLES:
        raise InputError(f"--role: must be one of {', '.join(ROLES)}, got {role!r}")
    token = TOKEN_PREFIX + secrets.token_urlsafe(24)
    site.store.create_all()
    with site.store.session() as s:
        s.add(TokenRow(sha256=_sha256(token), role=role, label=label))
    return token


@dataclass(frozen=True)
class TokenInfo:
    """A stored token as it may be shown: ``id`` is the first 12 hex digits of its SHA-256 (the
    token itself is never stored), ``created`` in UTC (ISO 8601)."""

    id: str
    role: str
    label: str
    created: str


def _info(row: TokenRow) -> TokenInfo:
    return TokenInfo(id=row.sha256[:12], role=row.role, label=row.label,
                     created=row.created.isoformat(timespec="seconds") if row.created else "")


def list_tokens(site: Site) -> list[TokenInfo]:
    """The site's tokens, oldest first."""
    from sqlalchemy import select

    site.store.create_all()
    with site.store.session() as s:
        return [_info(r) for r in s.scalars(select(TokenRow).order_by(TokenRow.created, TokenRow.sha256))]


def revoke_token(site: Site, key: str) -> TokenInfo:
    """Delete the token ``key`` names (the token itself, or its id from :func:`list_tokens`: at
    least 6 of its hex digits); requests with it are refused from then on. InputError when it
    names none or more than one."""
    from sqlalchemy import select

    key = key.strip()
    site.store.create_all()
    with site.store.session() as s:
        if key.startswith(TOKEN_PREFIX):
            rows = [r for r in [s.get(TokenRow, _sha256(key))] if r is not None]
        elif len(key) >= 6 and all(c in "0123456789abcdef" for c in key.lower()):
            rows = list(s.scalars(select(TokenRow).where(TokenRow.sha256.startswith(key.lower()))))
        else:
            raise InputError(f"TOKEN: expected a token ({TOKEN_PREFIX}…) or a token id (6 or more hex digits, "
                             f"from 'sitelens token list'), got {key!r}")
        if not rows:          # never any of the token itself: it may be live on another site
            shown = f"the token given (id {_sha256(key)[:12]})" if key.startswith(TOKEN_PREFIX) else f"id {key!r}"
            raise InputError(f"TOKEN: no token of site {site.config.name!r} matches {shown}")
        if len(rows) > 1:
            raise InputError(f"TOKEN: {key!r} matches {len(rows)} tokens; give more of the id")
        info = _info(rows[0])
        s.delete(rows[0])
    return info


def token_role(site: Site, token: str | None) -> str | None:
    """The role of ``token`` on ``site``, or None when it is unknown there."""
    if not token:
        return None
    digest = _sha256(token)
    with site.store.session() as s:
        row = s.get(TokenRow, digest)
        if row is None or not hmac.compare_digest(row.sha256, digest):
            return None
        return row.role


@dataclass(frozen=True)
class Access:
    """Who is asking, on which site: ``site_name`` as in the URL, the open ``site``, the ``role``."""

    site_name: str
    site: Site
    role: str

    @property
    def can_operate(self) -> bool:
        return self.role == "operator"


def request_token(conn: HTTPConnection) -> str | None:
    """The token a request or WebSocket carries (Authorization header, ``token`` query, cookie)."""
    auth = conn.headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip() or None
    return conn.query_params.get("token") or conn.cookies.get(COOKIE) or None


def lookup_site(conn: HTTPConnection, site: str) -> Site:
    """The served site named ``site`` (404 when this server does not serve it)."""
    sites: dict[str, Site] = conn.app.state.sites
    found = sites.get(site)
    if found is None:
        raise HTTPException(status_code=404, detail=f"site {site!r} is not served here")
    return found


def check_access(conn: HTTPConnection, site: str, need: str) -> Access:
    """Check the request's token for role ``need`` (operator|viewer) on ``site``; raises HTTPException."""
    found = lookup_site(conn, site)
    if not conn.app.state.settings.auth:
        return Access(site, found, "operator")
    token = request_token(conn)
    if token is None:
        raise HTTPException(status_code=401, detail="this needs a token (Authorization: Bearer, or ?token=)",
                            headers={"WWW-Authenticate": "Bearer"})
    role = token_role(found, token)
    if role is None:
        raise HTTPException(status_code=403, detail=f"the token is not valid for site {site!r}")
    if need == "operator" and role != "operator":
        raise HTTPException(status_code=403, detail="this needs an operator token; a viewer token may only read")
    return Access(site, found, role)


def require_viewer(conn: HTTPConnection, site: str) -> Access:
    """FastAPI dependency: any valid token of the site in the path (viewer or operator)."""
    return check_access(conn, site, "viewer")


def require_operator(conn: HTTPConnection, site: str) -> Access:
    """FastAPI dependency: an operator token of the site in the path."""
    return check_access(conn, site, "operator")
